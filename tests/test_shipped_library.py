"""The posterior library shipped in rockpipe/data (built by scripts/build_library.py).

Engine-free and fast: only the shipped netCDF files are read. The trend
tests check the data against the paper's qualitative statements (section
3.4, Figures 8 and 9), not against numbers taken from the data.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from rockpipe.bouncing.library import PosteriorLibrary
from rockpipe.bouncing.simulate import COEFFICIENTS
from rockpipe.data import shipped_library_path

ROOT = Path(__file__).resolve().parents[1]
#: The R_b/R_m range the library claims per grain shape (docs/library.md, rockpipe/data/README.md).
CLAIMED_RANGE = {"disc": (1.0, 5.0)}
#: The compact copy must stay small enough to ship in the wheel.
MAX_BYTES = 2_200_000


@pytest.fixture(scope="module")
def lib() -> PosteriorLibrary:
    return PosteriorLibrary.load(shipped_library_path())


@pytest.fixture(scope="module")
def provenance() -> dict:
    return json.loads((shipped_library_path() / "provenance.json").read_text())


def _nodes(lib, shape):
    entries = sorted((e for e in lib.index.values() if e["grain_shape"] == shape), key=lambda e: e["rb_rm"])
    return [(float(e["rb_rm"]), e["config_id"]) for e in entries]


def test_the_shipped_library_loads_and_is_compact(lib):
    folder = shipped_library_path()
    assert len(lib) >= 1
    for cid in lib.config_ids:
        assert (folder / lib.index[cid]["file"]).is_file()
    size = sum(f.stat().st_size for f in folder.iterdir() if f.is_file())
    assert size < MAX_BYTES, f"the shipped library is {size / 1e6:.2f} MB"


@pytest.mark.parametrize("shape", sorted(CLAIMED_RANGE))
def test_it_covers_the_claimed_range_of_each_shape(lib, shape):
    nodes = [r for r, _ in _nodes(lib, shape)]
    assert nodes, f"no {shape} nodes"
    low, high = CLAIMED_RANGE[shape]
    assert min(nodes) <= low and max(nodes) >= high, nodes
    law = lib.to_bounce_law(grain_shapes=[shape])
    assert law.rb_rm_range(shape) == (min(nodes), max(nodes))
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # inside the range: no clamping warning
        mid = lib.lookup(shape, 0.5 * (low + high))
    assert not mid.clamped and mid.M_a.shape[1:] == (9,)


def test_every_node_passed_its_diagnostics(lib):
    failed = {cid: e.get("failures") for cid, e in lib.index.items() if not e.get("diagnostics_ok")}
    assert not failed, f"nodes shipped although their fit failed its diagnostics: {failed}"


def test_draws_carry_named_dimensions(lib):
    for cid in lib.config_ids:
        post = lib.idata(cid).posterior
        assert post["M_a"].dims == ("chain", "draw", "coefficient")
        assert post["Sigma_a"].dims == ("chain", "draw", "coefficient", "coefficient2")
        assert list(post["coefficient"].values) == list(COEFFICIENTS)
        assert list(post["coefficient2"].values) == list(COEFFICIENTS)
        M, S = lib.draws(cid)
        assert len(M) == lib.index[cid]["kept_draws"] >= 400
        assert np.isfinite(M).all() and np.isfinite(S).all()
        np.testing.assert_allclose(S, np.swapaxes(S, 1, 2), atol=1e-6)
        assert (np.linalg.eigvalsh(S.astype(float)).min(axis=1) > 0).all(), f"{cid}: Sigma_a not PD"


def test_to_bounce_law_draws_operators_of_the_right_shape(lib):
    law = lib.to_bounce_law()
    assert set(CLAIMED_RANGE) <= set(law.shapes)
    n = 500
    params = law.draw_parameters(np.random.default_rng(3), n)
    shapes = np.full(n, "disc")
    rb_rm = np.linspace(1.0, 5.0, n)
    A1 = law.draw_A(params, shapes, rb_rm, np.random.default_rng(4))
    A2 = law.draw_A(params, shapes, rb_rm, np.random.default_rng(4))
    assert A1.shape == (n, 3, 3) and np.isfinite(A1).all()
    np.testing.assert_array_equal(A1, A2)      # same seed, same numbers
    assert law.n_clamped == 0
    # the drawn a_yy at a node follows the node's posterior predictive mean
    r0, cid0 = _nodes(lib, "disc")[0]
    A = law.draw_A(law.draw_parameters(np.random.default_rng(5), 4000), "disc", r0, np.random.default_rng(6))
    M, S = lib.draws(cid0)
    k = list(COEFFICIENTS).index("a_yy")
    sd = np.sqrt(S[:, k, k].mean() + M[:, k].var())
    assert abs(A[:, 1, 1].mean() - M[:, k].mean()) < 4 * sd / np.sqrt(4000)


def _coefficient_draws(lib, cid, name):
    M, S = lib.draws(cid)
    k = list(COEFFICIENTS).index(name)
    return M[:, k], np.sqrt(S[:, k, k])


def test_normal_restitution_like_coefficient_reverses_and_dissipates(lib):
    """m_yy is the normal restitution-like coefficient (v_y^re = a_yy v_y^in + ...): at every
    node the normal velocity must reverse and lose magnitude, -1 < m_yy < 0, by more than
    2 posterior sds on either side. (Its trend against R_b/R_m, Figure 8, is reported in
    docs/library.md rather than asserted: the paper's text gives no direction for it.)"""
    for r, cid in _nodes(lib, "disc"):
        m, _ = _coefficient_draws(lib, cid, "a_yy")
        assert -1 + 2 * m.std() < m.mean() < -2 * m.std(), (r, m.mean(), m.std())


def test_spread_of_the_operator_falls_with_boulder_size(lib):
    """Figure 9 and section 3.4: the spread s_i of the a_i comes from the surface roughness
    seen by the boulder, so it shrinks as R_b/R_m grows: the mean of the 9 posterior-mean
    s_i is smaller at the largest fitted R_b/R_m than at the smallest (discs)."""
    nodes = _nodes(lib, "disc")
    s = {}
    for r, cid in (nodes[0], nodes[-1]):
        _, S = lib.draws(cid)
        s[r] = float(np.sqrt(np.diagonal(S, axis1=1, axis2=2)).mean())
    assert s[nodes[-1][0]] < s[nodes[0][0]], s


def test_provenance_lists_every_node(lib, provenance):
    assert set(provenance["nodes"]) == set(lib.config_ids)
    assert re.fullmatch(r"[0-9a-f]{40}", provenance.get("rockpipe_commit") or ""), provenance.get("rockpipe_commit")
    assert "GPL-2.0-or-later" in provenance["licence"]
    for cid, node in provenance["nodes"].items():
        entry = lib.index[cid]
        assert node["database_sha256"] == entry["database_sha256"]
        assert re.fullmatch(r"[0-9a-f]{64}", node["campaign_parts_sha256"])
        assert isinstance(node["sample_seed"], int) and isinstance(node["fit"]["seed"], int)
        assert 0.05 < node["porosity"] < 0.4 and node["porosity"] == entry["porosity"]
        assert node["lammps_version"] and node["diagnostics"]["diagnostics_ok"] is True
        assert node["n_points"] >= 20 and node["n_impacts"] >= 20 * 27 * 0.9
        assert lib.idata(cid).attrs["database_sha256"] == entry["database_sha256"]


def test_the_readme_records_every_shipped_file(lib):
    readme = (shipped_library_path().parent / "README.md").read_text()
    assert "GPL-2.0-or-later" in readme
    for f in sorted(shipped_library_path().iterdir()):
        assert f.name in readme, f"rockpipe/data/README.md does not mention {f.name}"


def test_the_vaujany_scenario_uses_the_shipped_library(lib):
    from rockpipe.trajectory.bounce import MatrixBounceLaw
    from rockpipe.trajectory.scenario import load_scenario

    scenario = load_scenario(ROOT / "scenarios" / "vaujany" / "scenario.toml")
    assert scenario.bounce["law"] == "library"
    assert Path(scenario.bounce["library"]).resolve() == shipped_library_path().resolve()
    _, zones, _, law, _ = scenario.load()
    assert isinstance(law, MatrixBounceLaw)
    for shape, r_m in zip(zones.grain_shape, zones.mean_radius):
        assert shape in law.shapes
        # boulders of 0.8 +- 3 x 0.15 m^3 stay inside the fitted R_b/R_m range (no clamping)
        low, high = law.rb_rm_range(shape)
        r_b = (3 * np.array([0.8 - 0.45, 0.8 + 0.45]) / (4 * np.pi)) ** (1 / 3)
        assert low <= r_b[0] / r_m and r_b[1] / r_m <= high, (r_b / r_m, (low, high))
