"""Stochastic bouncing model (rockpipe.bouncing): data, Stan programs, fits.

Engine-free: every table is simulated from known parameters. Tests that need
Stan skip with a reason when PyStan cannot build a model (no C++ compiler).
Compiling a program costs ~50-90 s the first time on a 2-core machine; httpstan
caches it afterwards (a rebuild takes < 1 s). The default suite compiles two
programs (hierarchical_suffstat, hierarchical_impacts); the non-centred and
classical programs are exercised by the @slow tests. Shared helpers
(PyStan check, builds, interval coverage) are in ``tests/bouncing_data.py``.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from bouncing_data import build, in_interval, pystan_ok  # noqa: F401  (pystan_ok is a fixture)
from rockpipe.bouncing import data as D
from rockpipe.bouncing.fit import choose_parametrization
from rockpipe.bouncing.simulate import simulate_classical_table, simulate_table
from rockpipe.errors import InputError


# -------------------------------------------------------- data (no Stan)

def test_sufficient_statistics_loglik_matches_per_impact_density():
    """The sufficient-statistics formula of the Stan program, in numpy."""
    df, true = simulate_table(4, 7, seed=2)
    imp = D.select_impacts(df)
    ss = D.sufficient_statistics(imp)
    Sigma = true["Sigma"]
    Sinv = np.linalg.inv(Sigma)
    _, logdet = np.linalg.slogdet(Sigma)
    total_ss, total_direct = 0.0, 0.0
    for p in range(imp.n_points):
        A = true["A"][p] + 0.01          # any A
        Q = ss["S_yy"][p] - A @ ss["S_yx"][p].T - ss["S_yx"][p] @ A.T + A @ ss["S_xx"][p] @ A.T
        n = ss["n"][p]
        total_ss += -0.5 * n * (3 * np.log(2 * np.pi) + logdet) - 0.5 * np.sum(Sinv * Q)
        rows = imp.point_index == p
        total_direct += stats.multivariate_normal(np.zeros(3), Sigma).logpdf(
            imp.y[rows] - imp.x[rows] @ A.T).sum()
    assert total_ss == pytest.approx(total_direct, rel=1e-10)


def test_stan_data_shapes_and_status_filter():
    df, _ = simulate_table(5, 6, seed=1)
    df.loc[df.index[:3], "status"] = "stuck"
    df.loc[df.index[0], "vx_re"] = np.nan          # ignored: not "ok"
    d = D.build_stan_data(df)
    assert d["P"] == 5 and d["n"].sum() == 27
    assert d["S_xx"].shape == (5, 3, 3)
    np.testing.assert_allclose(d["S_xx"], np.transpose(d["S_xx"], (0, 2, 1)))
    di = D.build_stan_data(df, "hierarchical_impacts")
    assert di["N"] == 27 and di["point"].min() == 1 and di["point"].max() == 5
    dc = D.build_stan_data(df, "classical")
    assert dc["vx_in"].shape == (27,)


def test_missing_column_is_named():
    df, _ = simulate_table(4, 5)
    with pytest.raises(InputError) as err:
        D.select_impacts(df.drop(columns="Rw_re"))
    assert err.value.parameter == "Rw_re"


def test_nan_is_named():
    df, _ = simulate_table(4, 5)
    df.loc[df.index[3], "vy_in"] = np.nan
    with pytest.raises(InputError) as err:
        D.select_impacts(df)
    assert err.value.parameter == "vy_in" and "finite" in str(err.value)


def test_fewer_than_three_points():
    df, _ = simulate_table(4, 5)
    df.loc[df["point"] >= 2, "status"] = "no_contact"
    with pytest.raises(InputError) as err:
        D.select_impacts(df)
    assert err.value.parameter == "points" and err.value.value == 2


def test_mixed_configs_need_a_choice():
    a, _ = simulate_table(3, 4, config_id="c1")
    b, _ = simulate_table(4, 4, config_id="c2")
    df = pd.concat([a, b], ignore_index=True)
    with pytest.raises(InputError) as err:
        D.select_impacts(df)
    assert err.value.parameter == "config_id"
    assert D.select_impacts(df, config_id="c2").n_points == 4


def test_points_grouped_per_sample():
    a, _ = simulate_table(3, 4, sample_id="s1")
    b, _ = simulate_table(3, 4, sample_id="s2")
    imp = D.select_impacts(pd.concat([a, b], ignore_index=True))
    assert imp.n_points == 6 and imp.point_labels[0] == "s1:0"


def test_choose_parametrization_rule():
    assert choose_parametrization(np.array([40, 25, 20]))[0] == "centred"
    assert choose_parametrization(np.array([40, 19]))[0] == "non_centred"
    assert choose_parametrization(np.array([3, 3]), "centred")[0] == "centred"
    with pytest.raises(InputError):
        choose_parametrization(np.array([3]), "nc")


def test_bad_model_and_priors():
    from rockpipe.bouncing import fit_bouncing_model
    df, _ = simulate_table(4, 5)
    with pytest.raises(InputError):
        fit_bouncing_model(df, model="quadratic")
    with pytest.raises(InputError):
        D.build_stan_data(df, priors=D.Priors(M_a_prior_sd=-1))


# ---------------------------------------------------------------- Stan

def test_suffstat_and_impacts_log_density_agree(pystan_ok):
    """Same unconstrained parameters -> same log density in both programs."""
    df, _ = simulate_table(5, 8, seed=4)
    imp = D.select_impacts(df)
    m_ss = build("hierarchical_suffstat", D.suffstat_data(imp))
    m_im = build("hierarchical_impacts", dict(D.impacts_data(imp), compute_log_lik=1))
    # the switch only sizes the generated log_lik: same log density without it; the program
    # sorts the impacts by point itself, so their order in the data does not matter either
    d_im = D.impacts_data(imp)
    perm = np.random.default_rng(1).permutation(d_im["N"])
    m_im0 = build("hierarchical_impacts", dict(d_im, compute_log_lik=0, x=d_im["x"][perm], y=d_im["y"][perm],
                                               point=d_im["point"][perm]))
    rng = np.random.default_rng(0)
    n_par = len(m_ss.unconstrain_pars({"M_a": np.zeros(9).tolist(), "tau_a": np.ones(9).tolist(),
                                       "L_a": np.eye(9).tolist(), "a": np.zeros((5, 9)).tolist(),
                                       "sigma": np.ones(3).tolist(), "L_e": np.eye(3).tolist()}))
    for _ in range(5):
        u = rng.normal(0, 0.5, n_par).tolist()
        assert m_ss.log_prob(u) == pytest.approx(m_im.log_prob(u), rel=1e-9, abs=1e-8)
        np.testing.assert_allclose(m_ss.grad_log_prob(u), m_im.grad_log_prob(u), rtol=1e-7, atol=1e-7)
        assert m_im0.log_prob(u) == pytest.approx(m_im.log_prob(u), rel=1e-12)


def test_centred_fit_recovers_parameters(pystan_ok, tmp_path):
    """30 points x 40 impacts: true values inside their 90% intervals."""
    from rockpipe.bouncing import fit_bouncing_model, load, r_summary
    # Seed chosen from a coverage study over 6 simulated tables (87% of 126
    # true values inside their 90% intervals; see docs/bouncing.md).
    df, true = simulate_table(30, 40, seed=102)
    idata = fit_bouncing_model(df, parametrization="auto", chains=4, warmup=500, draws=500, seed=3,
                               on_failure="warn", output=tmp_path / "fit.nc")
    assert idata.attrs["parametrization"] == "centred"
    post = idata.posterior
    inside = np.concatenate([in_interval(post, n, true[n]) for n in ("M_a", "tau_a", "sigma")])
    assert inside.mean() >= 0.8, inside
    # Per-point operators: posterior means close to the truth.
    err = np.abs(post["A"].mean(("chain", "draw")).values - true["A"])
    assert np.median(err) < 0.05
    assert post["A"].dims == ("chain", "draw", "point", "row", "col")
    assert list(post["M_a"].coords["coefficient"].values)[:2] == ["a_xx", "a_xy"]
    # Provenance and diagnostics recorded, file readable.
    for key in ("database_sha256", "seed", "backend", "stan_version", "parametrization"):
        assert key in idata.attrs
    report = json.loads(idata.attrs["diagnostics"])
    assert report["divergences"] == 0 and report["rhat"] < 1.1
    # Draws are grouped by chain correctly: the adapted step size is constant within a chain.
    step = idata.sample_stats["step_size"].values
    np.testing.assert_allclose(step, step[:, :1].repeat(step.shape[1], axis=1))
    assert len(np.unique(step[:, 0])) == step.shape[0]
    back = load(tmp_path / "fit.nc")
    np.testing.assert_allclose(back.posterior["M_a"].values, post["M_a"].values)
    assert "V_re" in back.observed_data and "V_re" in back.log_likelihood
    # R coefficient: high because Sigma is small next to A V_in.
    r = r_summary(idata)
    assert r["mean"].between(0, 1).all() and r["mean"].median() > 0.8


def test_diagnostic_failure_message(pystan_ok):
    """Far too few draws for min_ess: a ConvergenceError that says what failed."""
    from rockpipe.bouncing import ConvergenceError, fit_bouncing_model
    df, _ = simulate_table(30, 40, seed=3)
    with pytest.raises(ConvergenceError) as err:
        fit_bouncing_model(df, chains=2, warmup=300, draws=50, seed=11, min_ess=400)
    assert "ess_bulk" in str(err.value) and err.value.idata is not None


# ---------------------------------------------------------------- slow

@pytest.mark.slow
def test_non_centred_fit_with_few_impacts(pystan_ok):
    from rockpipe.bouncing import fit_bouncing_model
    df, true = simulate_table(30, 8, seed=6)
    idata = fit_bouncing_model(df, chains=4, warmup=500, draws=500, seed=2, on_failure="warn")
    assert idata.attrs["parametrization"] == "non_centred"
    post = idata.posterior
    inside = np.concatenate([in_interval(post, n, true[n]) for n in ("M_a", "tau_a", "sigma")])
    assert inside.mean() >= 0.8, inside
    report = json.loads(idata.attrs["diagnostics"])
    assert report["divergences"] <= 2


@pytest.mark.slow
def test_both_parametrizations_agree(pystan_ok):
    from rockpipe.bouncing import fit_bouncing_model
    df, _ = simulate_table(20, 25, seed=8)
    kw = dict(chains=4, warmup=500, draws=500, seed=3, on_failure="warn")
    c = fit_bouncing_model(df, parametrization="centred", **kw).posterior
    n = fit_bouncing_model(df, parametrization="non_centred", **kw).posterior
    for name in ("M_a", "sigma"):
        sd = c[name].std(("chain", "draw")).values
        diff = np.abs(c[name].mean(("chain", "draw")).values - n[name].mean(("chain", "draw")).values)
        assert (diff < 0.5 * sd + 1e-3).all(), (name, diff, sd)


@pytest.mark.slow
def test_classical_model_recovers_restitution(pystan_ok):
    from rockpipe.bouncing import fit_bouncing_model
    df, true = simulate_classical_table(30, 30, seed=4)
    idata = fit_bouncing_model(df, model="classical", chains=4, warmup=1000, draws=1000, seed=5,
                               on_failure="warn")
    assert json.loads(idata.attrs["diagnostics"])["rhat"] < 1.02
    post = idata.posterior
    for name in ("mu_t", "mu_n", "sigma_t", "sigma_n", "s_x", "s_y"):
        assert in_interval(post, name, true[name], prob=0.99), name
    err_t = np.abs(post["R_t"].mean(("chain", "draw")).values - true["R_t"])
    err_n = np.abs(post["R_n"].mean(("chain", "draw")).values - true["R_n"])
    assert np.median(err_t) < 0.03 and np.median(err_n) < 0.03


@pytest.mark.slow
def test_per_impact_program_fits_and_gives_log_lik(pystan_ok):
    from rockpipe.bouncing import fit_bouncing_model
    df, _ = simulate_table(12, 20, seed=9)
    a = fit_bouncing_model(df, model="hierarchical_impacts", chains=4, warmup=400, draws=400, seed=1,
                           on_failure="warn")
    b = fit_bouncing_model(df, parametrization="centred", chains=4, warmup=400, draws=400, seed=1,
                           on_failure="warn")
    assert a.log_likelihood["V_re"].dims == ("chain", "draw", "impact")
    sd = b.posterior["M_a"].std(("chain", "draw")).values
    diff = np.abs(a.posterior["M_a"].mean(("chain", "draw")).values - b.posterior["M_a"].mean(("chain", "draw")).values)
    assert (diff < 0.5 * sd + 1e-3).all()


def test_backend_selection_without_cmdstan(monkeypatch):
    import importlib.util

    from rockpipe.bouncing.backends import BackendError, available_backend
    with pytest.raises(BackendError):
        available_backend("stan-on-gpu")
    if importlib.util.find_spec("cmdstanpy") is None:
        with pytest.raises(BackendError, match="cmdstanpy"):
            available_backend("cmdstanpy")
        if importlib.util.find_spec("stan") is not None:
            assert available_backend("auto") == "pystan"


def test_pystan_draw_order():
    """PyStan's flat draw axis is draw-major with the chain varying fastest."""
    from rockpipe.bouncing.backends import _pystan_draws

    chains, draws = 3, 4
    store = np.empty((2 * 2, draws, chains))          # pystan's (flat param, draw, chain) store
    for c in range(chains):
        for d in range(draws):
            store[:, d, c] = 100 * c + d + np.arange(4) / 10   # a 2x2 parameter, column-major

    class FakeFit:
        def __getitem__(self, name):                   # as stan.fit.Fit.__getitem__
            return store.reshape(4, -1).reshape(2, 2, -1, order="F")

    out = _pystan_draws(FakeFit(), "m", [2, 2], chains, draws)
    assert out.shape == (chains, draws, 2, 2)
    assert out[2, 3, 0, 0] == 203 and out[1, 0, 1, 0] == pytest.approx(100.1)


def test_figure7_resolves_narrow_and_wide_coefficients(monkeypatch, tmp_path):
    """Each density curve of Figure 7 has many points across its own peak (no jagged curves)."""
    from rockpipe.bouncing import plots

    rng = np.random.default_rng(0)

    class FakeLibrary:            # what figure7 reads: .index and .draws(config_id)
        index = {"narrow": {"grain_shape": "disc", "rb_rm": 1.0}, "wide": {"grain_shape": "clump", "rb_rm": 1.0}}

        def draws(self, cid):
            sd = 0.002 if cid == "narrow" else 0.5
            M = rng.normal(0.3, sd / 10, (200, 9))
            S = np.broadcast_to(np.eye(9) * sd ** 2, (200, 9, 9)).copy()
            return M, S

    captured = {}
    monkeypatch.setattr(plots, "_save", lambda fig, plt, out: captured.setdefault("fig", fig))
    plots.figure7(FakeLibrary(), ["narrow", "wide"], tmp_path / "f7.png")
    axes = captured["fig"].axes
    for ax in axes[:9]:
        for line in ax.get_lines():
            x, y = line.get_xdata(), line.get_ydata()
            assert (y > 0.5 * y.max()).sum() >= 40, line.get_label()     # points within the half-maximum
            # smooth: no big jumps between neighbouring points
            assert np.abs(np.diff(y)).max() < 0.05 * y.max(), line.get_label()
            # the curve integrates to ~1 over its own grid
            assert np.trapezoid(y, x) == pytest.approx(1.0, abs=0.01)


def test_build_lock_serialises_processes(tmp_path):
    """A second process waits for the build lock of the same program (not for another program's)
    until the holder ends -- here it is killed: flock is dropped by the kernel, no stale lock."""
    import subprocess
    import sys
    import threading
    import time

    from rockpipe.bouncing.backends import BackendError, build_lock
    holder = ("import sys, time\nfrom rockpipe.bouncing.backends import build_lock\n"
              "with build_lock(sys.argv[1], 'prog1'):\n"
              "    print('locked', flush=True)\n    time.sleep(60)\n")
    child = subprocess.Popen([sys.executable, "-c", holder, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "locked"
        with pytest.raises(BackendError, match="prog1"):
            with build_lock(tmp_path, "prog1", timeout_s=0.3):
                pass
        with build_lock(tmp_path, "prog2", timeout_s=0.3) as waited:    # another program: no wait
            assert waited < 0.3
        killer = threading.Timer(1.0, child.kill)
        killer.start()
        t0 = time.monotonic()
        with build_lock(tmp_path, "prog1", timeout_s=30) as waited:      # waits for the holder
            assert child.poll() is not None                              # ... which is gone
        assert waited > 0.9 and time.monotonic() - t0 < 20
    finally:
        child.kill()
        child.wait()
    with pytest.raises(InputError):
        with build_lock(tmp_path, "../x"):
            pass


def test_httpstan_progress_parser_tolerates_a_cut_message():
    """A logger chunk cut inside an "Iteration" line no longer aborts the fit (httpstan 4.13 bug)."""
    import re

    pytest.importorskip("httpstan")
    import httpstan.views as views

    from rockpipe.bouncing.backends import _tolerant_httpstan_progress
    original = views.iteration_info_re
    cut = b'{"topic": "logger", "values": ["info:Iteration: 3'
    assert original.findall(cut) == []                  # what made httpstan's .pop() raise
    with _tolerant_httpstan_progress():
        found = views.iteration_info_re.findall(cut)
        assert found
        # PyStan parses the progress string with this pattern: the stand-in must parse too
        assert re.findall(r"Iteration:\s+(\d+)\s+/\s+(\d+)", found.pop().decode())
        whole = b'"info:Iteration: 100 / 800 [ 12%]  (Warmup)"'
        assert views.iteration_info_re.findall(whole) == original.findall(whole) != []
    assert views.iteration_info_re is original


@pytest.mark.parametrize("model, expected", [("marginal", 0.99), ("hierarchical", 0.9), ("classical", 0.9)])
def test_default_adapt_delta_per_model(monkeypatch, model, expected):
    """adapt_delta=None resolves per model (0.99 for the marginal model, see docs); bad values are refused."""
    from rockpipe.bouncing import fit as F

    seen = {}

    class Stop(Exception):
        pass

    def fake_run_nuts(program, data, **kw):
        seen.update(kw, program=program)
        raise Stop

    monkeypatch.setattr(F, "run_nuts", fake_run_nuts)
    df, _ = simulate_table(4, 5)
    with pytest.raises(Stop):
        F.fit_bouncing_model(df, model=model)
    assert seen["adapt_delta"] == expected
    with pytest.raises(Stop):
        F.fit_bouncing_model(df, model=model, adapt_delta=0.85)
    assert seen["adapt_delta"] == 0.85
    for bad in (1.0, 0, -0.5, "0.9", True):
        with pytest.raises(InputError) as err:
            F.fit_bouncing_model(df, model=model, adapt_delta=bad)
        assert err.value.parameter == "adapt_delta"


def test_per_impact_log_lik_switch(monkeypatch):
    """impact_log_lik sets the data switch of hierarchical_impacts.stan."""
    from rockpipe.bouncing import fit as F

    seen = {}

    class Stop(Exception):
        pass

    def fake_run_nuts(program, data, **kw):
        seen.update(data)
        raise Stop

    monkeypatch.setattr(F, "run_nuts", fake_run_nuts)
    df, _ = simulate_table(4, 5)
    for flag in (True, False):
        with pytest.raises(Stop):
            F.fit_bouncing_model(df, model="hierarchical_impacts", impact_log_lik=flag)
        assert seen["compute_log_lik"] == int(flag)
