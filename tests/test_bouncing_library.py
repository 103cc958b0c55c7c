"""Posterior library, LOO comparison, Figures 7-9 and the ``fit`` CLI (engine-free).

A fake campaign database (two configurations, R_b/R_m 1 and 2, simulated
from the hierarchical model with off-diagonal coupling) is written with
rockpipe.campaign.database.write_part. Stan programs used:
hierarchical_suffstat (centred) and classical, both cached by httpstan after
their first build. Sampling is kept small (2 chains x 300 + 300).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from rockpipe.bouncing.simulate import default_true_parameters, simulate_table
from rockpipe.campaign.database import COLUMNS, write_metadata, write_part

SAMPLING = dict(chains=2, warmup=300, draws=300, seed=5)
RELAXED = dict(max_rhat=1.05, min_ess=100)
N_POINTS, N_IMPACTS = 20, 25


def truth(rb):
    t = default_true_parameters()
    t.M_a = t.M_a.copy()
    t.M_a[2] = -0.15                    # a_xw: rotation -> tangential coupling
    t.M_a[6] = 0.25                     # a_wx
    t.M_a[0] = 0.60 - 0.1 * (rb - 1)    # a_xx decreases with R_b/R_m
    t.M_a[8] = 0.30 + 0.05 * (rb - 1)
    return t


def campaign_table(df: pd.DataFrame) -> pd.DataFrame:
    """Add the remaining database columns; V is the impact index (unique impact keys)."""
    df = df.copy()
    df["V"] = df.groupby("point").cumcount().astype(float)
    df["alpha"] = 0.0
    df["omega"] = 0.0
    df["x"] = df["point"].astype(float)
    for col in ("contact_duration", "penetration"):
        df[col] = 0.0
    for col in ("n_contact_phases", "max_contacts"):
        df[col] = 1
    df["reason"] = ""
    return df[list(COLUMNS)].astype(COLUMNS)


@pytest.fixture(scope="module")
def pystan_ok():
    try:
        import stan  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"pystan not importable: {exc}")
    if shutil.which("g++") is None and shutil.which("c++") is None:
        pytest.skip("no C++ compiler on PATH: PyStan cannot build models")
    return True


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    folder = tmp_path_factory.mktemp("campaign")
    tables = {}
    for rb, seed in ((1.0, 11), (2.0, 12)):
        cid = f"discs/Rb{rb:g}"
        df, _ = simulate_table(N_POINTS, N_IMPACTS, truth=truth(rb), seed=seed, config_id=cid, sample_id="discs")
        tables[cid] = df
        write_part(folder, campaign_table(df), name=cid.replace("/", "_"))
    write_metadata(folder, {"samples": {"discs": {"porosity": 0.2, "grain_shape": "disc"}}})
    return folder, tables


@pytest.fixture(scope="module")
def library(pystan_ok, campaign, tmp_path_factory):
    from rockpipe.bouncing.library import fit_library
    out = tmp_path_factory.mktemp("library")
    lib = fit_library(campaign[0], out, **SAMPLING, **RELAXED)
    return lib


# ------------------------------------------------------------ no Stan

def test_config_metadata(campaign):
    from rockpipe.bouncing.library import campaign_configs, parse_config_id
    assert parse_config_id("s1/Rb2.5") == ("s1", 2.5)
    cfgs = campaign_configs(campaign[0])
    assert [(c["config_id"], c["grain_shape"], c["rb_rm"], c["porosity"]) for c in cfgs] == [
        ("discs/Rb1", "disc", 1.0, 0.2), ("discs/Rb2", "disc", 2.0, 0.2)]


def test_cli_bad_input_exit_2(tmp_path, campaign, capsys):
    from rockpipe.bouncing.cli import main
    _, tables = campaign
    bad = tables["discs/Rb1"].copy()
    bad.loc[bad.index[4], "vy_re"] = np.nan
    write_part(tmp_path / "nan", campaign_table(bad))
    assert main(["fit", str(tmp_path / "nan"), "--out", str(tmp_path / "x.nc")]) == 2
    err = capsys.readouterr().err
    assert "vy_re" in err and len(err.strip().splitlines()) == 1
    few = tables["discs/Rb1"][lambda d: d["point"] < 2]
    write_part(tmp_path / "few", campaign_table(few))
    assert main(["fit", str(tmp_path / "few"), "--out", str(tmp_path / "x.nc")]) == 2
    assert "points" in capsys.readouterr().err
    assert main(["fit", str(tmp_path / "missing"), "--out", str(tmp_path / "x.nc")]) == 2
    both = main(["fit", str(tmp_path / "few"), "--library", str(tmp_path / "few"), "--out", str(tmp_path)])
    assert both == 2
    assert main(["fit", str(campaign[0]), "--out", str(tmp_path / "x.nc")]) == 2     # two configs, none chosen
    assert "config_id" in capsys.readouterr().err
    write_part(tmp_path / "nocol", campaign_table(tables["discs/Rb1"]).drop(columns="Rw_re"))
    assert main(["fit", str(tmp_path / "nocol"), "--out", str(tmp_path / "x.nc")]) == 2
    assert "Rw_re" in capsys.readouterr().err
    assert main(["fit", "--library", str(tmp_path / "nocol"), "--out", str(tmp_path / "lib")]) == 2
    assert not (tmp_path / "x.nc").exists()


# ------------------------------------------------------------ Stan

def test_library_fit_and_index(library, campaign):
    from rockpipe.bouncing.library import PosteriorLibrary, fit_library
    folder = library.folder
    index = json.loads((folder / "index.json").read_text())["entries"]
    assert sorted(index) == ["discs/Rb1", "discs/Rb2"]
    for cid, e in index.items():
        assert (folder / e["file"]).is_file()
        assert e["grain_shape"] == "disc" and e["porosity"] == 0.2 and e["rb_rm"] in (1.0, 2.0)
        assert len(e["database_sha256"]) == 64 and e["parametrization"] == "centred"
        assert e["diagnostics_ok"], e["failures"]
        assert {"rhat", "ess_bulk", "divergences"} <= set(e)
    # Resumable: same database -> nothing refitted.
    again = fit_library(campaign[0], folder, **SAMPLING, **RELAXED)
    assert again.fitted == [] and sorted(again.skipped) == ["discs/Rb1", "discs/Rb2"]
    # A changed database hash -> that config (only) is refitted.
    index["discs/Rb2"]["database_sha256"] = "changed"
    (folder / "index.json").write_text(json.dumps({"version": 1, "entries": index}))
    again = fit_library(campaign[0], folder, **SAMPLING, **RELAXED)
    assert again.fitted == ["discs/Rb2"] and again.skipped == ["discs/Rb1"]
    stored = json.loads((folder / "index.json").read_text())["entries"]["discs/Rb2"]["database_sha256"]
    assert stored != "changed" and len(stored) == 64
    lib = PosteriorLibrary.load(folder)
    assert len(lib) == 2 and list(lib.table()["rb_rm"]) == [1.0, 2.0]
    # Recovery of the R_b/R_m trend in a_xx.
    m1 = lib.draws("discs/Rb1")[0][:, 0].mean()
    m2 = lib.draws("discs/Rb2")[0][:, 0].mean()
    assert m1 - m2 > 0.03


def test_lookup_interpolation_and_clamp(library):
    from rockpipe.bouncing.library import PosteriorLibrary
    lib = PosteriorLibrary.load(library.folder)
    M1, S1 = lib.draws("discs/Rb1")
    M2, S2 = lib.draws("discs/Rb2")
    at1 = lib.lookup("disc", 1.0)
    np.testing.assert_allclose(at1.M_a, M1)
    np.testing.assert_allclose(at1.Sigma_a, S1)
    mid = lib.lookup("disc", 1.25, porosity=0.2)
    assert mid.nodes == [("discs/Rb1", 0.75), ("discs/Rb2", 0.25)] and not mid.clamped
    np.testing.assert_allclose(mid.M_a, 0.75 * M1 + 0.25 * M2)          # same draw counts: paired by index
    L = 0.75 * np.linalg.cholesky(S1) + 0.25 * np.linalg.cholesky(S2)
    np.testing.assert_allclose(mid.Sigma_a, L @ np.swapaxes(L, 1, 2), rtol=1e-6, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(mid.Sigma_a) > 0)
    with pytest.warns(UserWarning, match="clamped"):
        out = lib.lookup("disc", 3.0)
    assert out.clamped
    np.testing.assert_allclose(out.M_a, M2)
    from rockpipe.errors import InputError
    with pytest.raises(InputError):
        lib.lookup("clump", 1.0)


def test_to_bounce_law(library):
    from rockpipe.trajectory.bounce import MatrixBounceLaw
    law = library.to_bounce_law()
    assert isinstance(law, MatrixBounceLaw)
    assert law.shapes == ("disc",) and law.rb_rm_range("disc") == (1.0, 2.0)
    r, items = law._shapes["disc"]
    M, S = library.draws("discs/Rb1")
    n = SAMPLING["chains"] * SAMPLING["draws"]
    assert items[0][1].shape == (n, 9) and items[0][2].shape == (n, 9, 9)
    np.testing.assert_allclose(items[0][1], M)
    # Draws read by name: M_a matches the posterior variable's coefficient labels.
    post = library.idata("discs/Rb1").posterior
    np.testing.assert_allclose(M[:, 4], post["M_a"].sel(coefficient="a_yy").values.ravel())
    rng = np.random.default_rng(0)
    A = law.draw_A(law.draw_parameters(rng, 500), "disc", 1.5, rng)
    assert A.shape == (500, 3, 3) and law.n_clamped == 0
    assert A[:, 1, 1].mean() < 0


def test_loo_prefers_hierarchical(library, campaign):
    from rockpipe.bouncing import fit_bouncing_model
    from rockpipe.bouncing.compare import compare_models, pointwise_log_lik, simplified_check
    hier = library.idata("discs/Rb1")
    # Per-point log-lik recomputed from A and Sigma matches the stored one (all 3 components).
    full = pointwise_log_lik(hier, ("vx", "vy", "Rw"), method="conditional").values
    np.testing.assert_allclose(full, hier.log_likelihood["V_re"].transpose("chain", "draw", "point").values,
                               rtol=1e-8, atol=1e-6)
    # Marginal (A_p integrated out) = the stacked Gaussian density of the point's (vx, vy).
    post, p, ci, coef = hier.posterior, 3, [0, 1], list(range(6))
    x, y = hier.constant_data["V_in"].values, hier.observed_data["V_re"].values
    rows = hier.constant_data["point_index"].values == p
    M, Sa, Sig = (post[v].values[1, 17] for v in ("M_a", "Sigma_a", "Sigma"))
    X = np.concatenate([np.kron(np.eye(2), xk[None]) for xk in x[rows]])
    cov = X @ Sa[np.ix_(coef, coef)] @ X.T + np.kron(np.eye(rows.sum()), Sig[np.ix_(ci, ci)])
    direct = stats.multivariate_normal(X @ M[coef], cov).logpdf(y[rows][:, ci].ravel())
    assert pointwise_log_lik(hier).values[1, 17, p] == pytest.approx(direct, rel=1e-9)
    table = campaign[1]["discs/Rb1"]
    classical = fit_bouncing_model(table, model="classical", on_failure="ignore", **SAMPLING)
    ll_c = pointwise_log_lik(classical, method="conditional")
    np.testing.assert_allclose(ll_c.sum("point").values, classical.log_likelihood["V_re"].sum("impact").values)
    pc = classical.posterior
    m_t, s_t, e_x, m_n, s_n, e_y = (float(pc[v].values[0, 9]) for v in ("mu_t", "sigma_t", "s_x", "mu_n",
                                                                           "sigma_n", "s_y"))
    xr_, yr = x[rows], y[rows]
    direct = sum(stats.multivariate_normal(m * xr_[:, i], e ** 2 * np.eye(len(xr_)) + s ** 2 * np.outer(xr_[:, i], xr_[:, i]))
                 .logpdf(yr[:, i]) for i, (m, s, e) in enumerate(((m_t, s_t, e_x), (m_n, s_n, e_y))))
    assert pointwise_log_lik(classical).values[0, 9, p] == pytest.approx(direct, rel=1e-9)
    for method in ("marginal", "conditional"):
        cmp = compare_models({"hierarchical": hier, "classical": classical}, method=method)
        assert cmp.index[0] == "hierarchical"
        assert cmp.loc["classical", "elpd_diff"] > 4 * cmp.loc["classical", "dse"]
        assert (cmp["n_points"] == N_POINTS).all()
    check = simplified_check(hier)
    assert list(check.index) == ["vx", "vy", "Rw"] and "median_R" in check and isinstance(check.attrs["ok"], bool)


def test_plots(library, tmp_path):
    from rockpipe.bouncing.plots import library_plots
    paths = library_plots(library, tmp_path / "figs")
    for name in ("figure7", "figure8", "figure9"):
        assert paths[name].is_file() and paths[name].stat().st_size > 10_000


def test_cli_fit_exit_codes(library, campaign, tmp_path, capsys):
    from rockpipe.bouncing.cli import main
    db = str(campaign[0])
    base = ["fit", db, "--config-id", "discs/Rb1", "--chains", "2", "--warmup", "300", "--seed", "5"]
    # Too few draws for the default min ESS 400: exit 1, draws kept aside.
    out = tmp_path / "post.nc"
    assert main(base + ["--draws", "40", "--out", str(out)]) == 1
    assert not out.exists() and (tmp_path / "post.failed.nc").is_file()
    assert "ess_bulk" in capsys.readouterr().err
    assert main(base + ["--draws", "40", "--out", str(out), "--keep-failed"]) == 0
    assert out.is_file()
    # Passing fit (same settings as the library: httpstan returns the cached fit).
    good = tmp_path / "good.nc"
    assert main(base + ["--draws", "300", "--max-rhat", "1.05", "--min-ess", "100", "--out", str(good)]) == 0
    assert good.is_file()
    # Library through the CLI: up to date -> nothing fitted; --plots; fit-plots.
    lib_args = ["fit", "--library", db, "--out", str(library.folder), "--chains", "2", "--warmup", "300",
                "--draws", "300", "--seed", "5", "--max-rhat", "1.05", "--min-ess", "100"]
    assert main(lib_args + ["--plots", str(tmp_path / "p1")]) == 0
    assert "0 fitted, 2 up to date" in capsys.readouterr().out
    assert (tmp_path / "p1" / "figure8.png").is_file()
    assert main(["fit-plots", str(library.folder), "--out", str(tmp_path / "p2")]) == 0
    assert (tmp_path / "p2" / "figure7.png").is_file()
    assert main(["fit-plots", str(tmp_path / "nolib"), "--out", str(tmp_path / "p3")]) == 2


def _fake_fit(path, M, S, reverse=False):
    """A minimal InferenceData with M_a and Sigma_a (optionally stored in reversed coefficient order)."""
    import arviz as az
    from rockpipe.bouncing.simulate import COEFFICIENTS
    coef = list(COEFFICIENTS)[::-1] if reverse else list(COEFFICIENTS)
    order = [list(COEFFICIENTS).index(c) for c in coef]
    idata = az.from_dict(posterior={"M_a": M[..., order], "Sigma_a": S[..., order, :][..., order]},
                         coords={"coefficient": coef, "coefficient2": coef},
                         dims={"M_a": ["coefficient"], "Sigma_a": ["coefficient", "coefficient2"]})
    idata.to_netcdf(str(path))


def test_fake_library_selection_rules(tmp_path):
    """Porosity choice, shapes, name-based reading and Figure 7's default pair (no Stan)."""
    from rockpipe.bouncing.library import INDEX_FILE, PosteriorLibrary, _write_index
    from rockpipe.bouncing.plots import default_pair, library_plots
    from rockpipe.errors import InputError
    rng = np.random.default_rng(1)
    index = {}
    for shape, por, rb in (("disc", 0.2, 1.0), ("disc", 0.2, 3.0), ("disc", 0.25, 1.0), ("clump", 0.3, 1.5),
                           ("clump", 0.3, 2.5)):
        cid = f"{shape}{por}/Rb{rb:g}"
        M = rng.normal(0, 0.3, (2, 50, 9)) + rb
        S = np.broadcast_to(np.eye(9) * 0.01 * rb, (2, 50, 9, 9)).copy()
        name = cid.replace("/", "__") + ".nc"
        _fake_fit(tmp_path / name, M, S, reverse=(shape == "clump"))
        index[cid] = {"config_id": cid, "grain_shape": shape, "porosity": por, "rb_rm": rb, "file": name,
                      "diagnostics_ok": True}
    _write_index(tmp_path, index)
    assert (tmp_path / INDEX_FILE).is_file()
    lib = PosteriorLibrary.load(tmp_path)
    # Reversed storage order is undone by name.
    M, S = lib.draws("clump0.3/Rb1.5")
    assert M.shape == (100, 9) and np.allclose(M.mean(0), 1.5, atol=0.15)
    with pytest.raises(InputError, match="porosit"):
        lib.lookup("disc", 2.0)                        # two fitted porosities: must choose
    with pytest.warns(UserWarning, match="nearest"):
        out = lib.lookup("disc", 2.0, porosity=0.21)
    assert out.porosity == 0.2 and [w for _, w in out.nodes] == [0.5, 0.5]
    np.testing.assert_allclose(out.Sigma_a[0], np.eye(9) * 0.01 * (0.5 * 1 + 0.5 * np.sqrt(3)) ** 2)
    law = lib.to_bounce_law(porosity={"disc": 0.2, "clump": 0.3})
    assert set(law.shapes) == {"disc", "clump"} and law.rb_rm_range("clump") == (1.5, 2.5)
    pair = default_pair(lib)
    assert {lib.index[c]["grain_shape"] for c in pair} == {"disc", "clump"}
    paths = library_plots(lib, tmp_path / "figs")
    assert all(p.is_file() for p in paths.values())
