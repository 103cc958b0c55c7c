"""Energy cap at impacts (issue 5): a bounce never creates kinetic energy (default), off = the paper's law."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rockpipe.errors import InputError
from rockpipe.trajectory import (ClassicalBounceLaw, GridSpec, MatrixBounceLaw, Raster, Release, SoilParams, Zones,
                                 load_scenario, simulate, surface_from_dem)
from rockpipe.trajectory.bounce import cap_energy

ENGINES = ["numba", "numpy"]


def _slope(angle=30.0, length=60.0, n=(100, 20)):
    """A 2D slope (fall line along x) flattening into a run-out, 1 m cells."""
    spec = GridSpec(0.0, 0.0, 1.0, 1.0, n[0], n[1])
    xc, yc = spec.centres()
    X, _ = np.meshgrid(xc, yc)
    return surface_from_dem(Raster(np.where(X < length, (length - X) * np.tan(np.radians(angle)), 0.0), spec))


def _case():
    zones = Zones.uniform(SoilParams((3 * 0.5 / (4 * np.pi)) ** (1 / 3), "disc"))     # R_b / R_m = 1
    # release on the fall line, velocity along it: every impact stays in the x-z plane (spin along y)
    rel = Release(points=[[5.0, 10.0]], velocity=(1.0, 0.0, 0.0), fall_height=3.0, volume=("fixed", 0.5))
    return _slope(), zones, rel


def _law(M, sd=0.0):
    """Matrix law from a row-major M_a (one node), Sigma_a = sd^2 I (tiny jitter if sd = 0)."""
    return MatrixBounceLaw({("disc", 1.0): (np.asarray(M, float), max(sd ** 2, 1e-30) * np.eye(9))})


GAIN = [1.2, 0, 0, 0, -1.2, 0, 0, 0, 1.2]           # |V_re| = 1.2 |V_in|: every bounce gains 44 %


def test_cap_energy_function():
    v = np.array([[3.0, 0.0, -4.0], [1.0, 0.0, -1.0]])
    om = np.array([[0.0, 2.0, 0.0], [0.0, 0.0, 0.0]])
    R = np.array([0.5, 0.5])
    lim = (v ** 2).sum(1) + 0.4 * R ** 2 * (om ** 2).sum(1)
    V_re = np.array([[6.0, 2.0, 1.0], [0.5, 0.5, 0.1]])   # first gains, second loses
    out, capped = cap_energy(V_re, v, om, R)
    assert capped.tolist() == [True, False]
    e = out[:, 0] ** 2 + out[:, 1] ** 2 + 0.4 * out[:, 2] ** 2
    np.testing.assert_allclose(e[0], lim[0], rtol=1e-12)
    np.testing.assert_allclose(out[0] / V_re[0], out[0, 0] / V_re[0, 0])   # direction kept (one factor)
    assert np.array_equal(out[1], V_re[1])


@pytest.mark.parametrize("engine", ENGINES)
def test_gaining_law_capped_at_every_bounce(engine):
    surf, zones, rel = _case()
    kw = dict(engine=engine, deviation=False, rolling="law", max_impacts=12, record_paths=0)
    on = simulate(surf, zones, rel, _law(GAIN), 3, seed=1, **kw)
    off = simulate(surf, zones, rel, _law(GAIN), 3, seed=1, energy_cap=False, **kw)
    a, b = on.impacts, off.impacts
    assert len(a) >= 12 and len(b) >= 6
    # with the cap: no impact increases the energy and every one (all gain) is counted
    assert np.all(a.E_out <= a.E_in * (1 + 1e-9))
    np.testing.assert_allclose(a.E_out, a.E_in, rtol=1e-6)
    assert on.n_capped == len(a) and on.settings["energy_cap"] is True
    # without it: exactly V_re = A V_in and the energy grows by 1.44 at every bounce
    assert off.n_capped == 0 and off.settings["energy_cap"] is False
    Vin, Vre = b[["Vin_t", "Vin_n", "Vin_w"]].to_numpy(), b[["Vre_t", "Vre_n", "Vre_w"]].to_numpy()
    np.testing.assert_allclose(Vre, Vin * [1.2, -1.2, 1.2], rtol=1e-6, atol=1e-5)   # Cholesky jitter ~1e-7
    np.testing.assert_allclose(b.E_out, 1.44 * b.E_in, rtol=1e-6)
    first = b.groupby("boulder").E_in.first().to_numpy()
    last = b.groupby("boulder").E_out.last().to_numpy()
    assert np.all(last > 2 * first)


@pytest.mark.parametrize("engine", ENGINES)
def test_cap_changes_only_gaining_bounces_and_draws_nothing(engine):
    # a noisy law: some bounces gain, most lose. The first impact of each boulder has the same incident
    # state and (same RNG consumption) the same A with and without the cap
    surf, zones, rel = _case()
    law = _law([0.8, 0, 0, 0, -0.6, 0, 0, 0, 0.3], sd=0.3)
    kw = dict(engine=engine, record_paths=0, max_impacts=3)
    on = simulate(surf, zones, rel, law, 200, seed=5, **kw)
    off = simulate(surf, zones, rel, law, 200, seed=5, energy_cap=False, **kw)
    fa = on.impacts.groupby("boulder").head(1).set_index("boulder")
    fb = off.impacts.groupby("boulder").head(1).set_index("boulder")
    assert fa.index.equals(fb.index) and len(fa) == 200
    np.testing.assert_array_equal(fa[["Vin_t", "Vin_n", "Vin_w"]], fb[["Vin_t", "Vin_n", "Vin_w"]])
    bounce = ~fb.rolled.to_numpy()                         # rolling onsets and vn_min rows are not pure A V_in
    gain = (fb.E_out > fb.E_in).to_numpy()
    assert 5 <= (gain & bounce).sum() <= 150                # the law does both
    lose = bounce & ~gain
    np.testing.assert_array_equal(fa[lose].to_numpy(), fb[lose].to_numpy())   # untouched, bit for bit
    g = bounce & gain
    Va, Vb = fa[["Vre_t", "Vre_n", "Vre_w"]].to_numpy()[g], fb[["Vre_t", "Vre_n", "Vre_w"]].to_numpy()[g]
    s = Va / Vb                                             # one factor < 1 per bounce
    np.testing.assert_allclose(s, s[:, :1] * np.ones((1, 3)), rtol=1e-9)
    assert np.all(s[:, 0] < 1)
    np.testing.assert_allclose(fa.E_out.to_numpy()[g], fa.E_in.to_numpy()[g], rtol=1e-6)
    assert np.all(on.impacts.E_out <= on.impacts.E_in * (1 + 1e-9))
    assert on.n_capped >= (g).sum() and off.n_capped == 0


def _bytes(r):
    parts = [r.reason, r.stop_position, r.stop_time, r.n_impacts, r.max_energy, r.line_hmax, r.line_ecmax,
             r.pass_count, r.impacts.to_numpy(float), r.cell_records.to_numpy(float)]
    return b"".join(np.ascontiguousarray(p).tobytes() for p in parts)


@pytest.mark.parametrize("engine", ENGINES)
def test_dissipative_law_byte_identical_with_or_without_cap(engine):
    # R_n, R_t <= 1 and no reflected spin: no bounce can gain, so the cap must change nothing at all
    surf, zones, rel = _case()
    kw = dict(engine=engine, lines=[[[30, 0], [30, 20]]], record_paths=0)
    on = simulate(surf, zones, rel, ClassicalBounceLaw(), 60, seed=3, **kw)
    off = simulate(surf, zones, rel, ClassicalBounceLaw(), 60, seed=3, energy_cap=False, **kw)
    assert on.n_capped == 0 and len(on.impacts) > 100
    assert _bytes(on) == _bytes(off)


def test_energy_cap_must_be_a_bool():
    surf, zones, rel = _case()
    with pytest.raises(InputError) as exc:
        simulate(surf, zones, rel, ClassicalBounceLaw(), 1, energy_cap="yes")
    assert exc.value.parameter == "energy_cap"


VAUJANY = Path(__file__).resolve().parents[1] / "scenarios" / "vaujany" / "scenario.toml"


@pytest.mark.parametrize("value, expected", [("", None), ("energy_cap = false\n", False),
                                             ("energy_cap = true\n", True)])
def test_scenario_key(tmp_path, value, expected):
    if not VAUJANY.exists():
        pytest.skip("scenarios/vaujany is absent")
    text = VAUJANY.read_text().replace('path = "terrain.asc"', f'path = "{VAUJANY.parent / "terrain.asc"}"')
    text = text.replace('library = "../../rockpipe/data/library"',
                        f'library = "{VAUJANY.parents[2] / "rockpipe" / "data" / "library"}"')
    text = text.replace("[simulation]\n", "[simulation]\n" + value)
    (tmp_path / "s.toml").write_text(text)
    sc = load_scenario(tmp_path / "s.toml")
    assert sc.simulate_kwargs.get("energy_cap") is expected
    (tmp_path / "bad.toml").write_text(text.replace("[simulation]\n", "[simulation]\nenergy_cap = 1\n")
                                       if not value else text.replace(value, "energy_cap = \"no\"\n"))
    with pytest.raises(InputError) as exc:
        load_scenario(tmp_path / "bad.toml")
    assert exc.value.parameter == "simulation.energy_cap"
