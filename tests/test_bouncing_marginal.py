"""The marginalised bouncing model (stan/hierarchical_marginal.stan).

Given (M_a, Sigma_a, Sigma) the per-point operator a_p = vec(A_p) is
conjugate Gaussian, so the program integrates it out in closed form. These
tests check that closed form three independent ways:

* numpy, no Stan: the textbook conditional-Gaussian formula equals the exact
  dense Gaussian of the stacked observations of a point,
  y_p ~ N(X_p M_a, X_p Sigma_a X_p' + I kron Sigma), and a Monte-Carlo
  integral over a_p on a tiny case;
* Stan vs numpy: differences of the marginal program's log density between
  two data sets (priors identical) equal the numpy differences;
* Stan vs Stan (Bayes' rule): log p_centred(theta, a) - log p_marginal(theta)
  = sum_p log N(a_p | conditional mean, conditional covariance), which ties
  the priors/Jacobians of both programs together and checks the
  conditional distribution used to draw A_p in generated quantities.

Posterior agreement with the centred program is @slow.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from bouncing_data import FIXED_PRIORS, build, pystan_ok, simulated  # noqa: F401  (pystan_ok is a fixture)
from rockpipe.bouncing import data as D
from rockpipe.bouncing.simulate import simulate_table
from rockpipe.errors import InputError


# ------------------------------------------------------------------ numpy

def design(x):
    """Stacked design of one point: rows (k, r), columns vec(A) row-major."""
    return np.concatenate([np.kron(np.eye(3), xk[None, :]) for xk in x])      # (3n, 9)


def marginal_loglik_closed_form(S_xx, S_yx, S_yy, n, M_a, Sigma_a, Sigma):
    """The brief's form, with explicit inverses (independent of the Stan code)."""
    Sinv = np.linalg.inv(Sigma)
    Qa = np.linalg.inv(Sigma_a)
    Pp = np.kron(Sinv, S_xx)                      # precision of vec(A), row-major
    h = (Sinv @ S_yx).reshape(-1)                 # row-major vec
    K = Pp + Qa
    b = h + Qa @ M_a
    return (-1.5 * n * np.log(2 * np.pi) - 0.5 * n * np.linalg.slogdet(Sigma)[1]
            - 0.5 * np.trace(Sinv @ S_yy) + 0.5 * b @ np.linalg.solve(K, b)
            - 0.5 * M_a @ Qa @ M_a - 0.5 * np.linalg.slogdet(Sigma_a)[1] - 0.5 * np.linalg.slogdet(K)[1])


def conditional(S_xx, S_yx, M_a, Sigma_a, Sigma):
    """Mean and covariance of a_p | y_p, M_a, Sigma_a, Sigma."""
    Sinv = np.linalg.inv(Sigma)
    Qa = np.linalg.inv(Sigma_a)
    K = np.kron(Sinv, S_xx) + Qa
    cov = np.linalg.inv(K)
    return cov @ ((Sinv @ S_yx).reshape(-1) + Qa @ M_a), cov


def random_hyper(rng):
    M_a = rng.normal(0, 0.5, 9)
    tau = rng.uniform(0.05, 0.3, 9)
    C = stats.random_correlation.rvs(_eig(rng, 9), random_state=rng)
    sig = rng.uniform(0.2, 0.6, 3)
    Ce = stats.random_correlation.rvs(_eig(rng, 3), random_state=rng)
    return M_a, tau[:, None] * C * tau[None, :], sig[:, None] * Ce * sig[None, :]


def _eig(rng, k):
    e = rng.uniform(0.3, 1.7, k)
    return e * k / e.sum()


def test_kronecker_order_of_row_major_vec():
    """A x = (I kron x') vec(A) and sum_k X_k' S^-1 X_k = S^-1 kron S_xx, X_k' S^-1 y = vec(S^-1 y x')."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    x = rng.normal(size=(5, 3))
    y = rng.normal(size=(5, 3))
    S = np.cov(rng.normal(size=(3, 10))) + np.eye(3)
    Sinv = np.linalg.inv(S)
    X = design(x)
    np.testing.assert_allclose(X @ A.reshape(-1), (x @ A.T).reshape(-1))
    Pbig = X.T @ np.kron(np.eye(5), Sinv) @ X
    np.testing.assert_allclose(Pbig, np.kron(Sinv, x.T @ x), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(X.T @ np.kron(np.eye(5), Sinv) @ y.reshape(-1),
                               (Sinv @ y.T @ x).reshape(-1), rtol=1e-12, atol=1e-12)


def test_closed_form_equals_dense_stacked_gaussian():
    """Exact check: y_p (3 n_p) ~ N(X M_a, X Sigma_a X' + I kron Sigma)."""
    rng = np.random.default_rng(1)
    df, _ = simulate_table(3, np.array([1, 4, 9]), seed=3)
    imp = D.select_impacts(df)
    ss = D.sufficient_statistics(imp)
    for _ in range(5):
        M_a, Sigma_a, Sigma = random_hyper(rng)
        for p in range(imp.n_points):
            rows = imp.point_index == p
            X = design(imp.x[rows])
            n = int(rows.sum())
            cov = X @ Sigma_a @ X.T + np.kron(np.eye(n), Sigma)
            dense = stats.multivariate_normal(X @ M_a, cov).logpdf(imp.y[rows].reshape(-1))
            closed = marginal_loglik_closed_form(ss["S_xx"][p], ss["S_yx"][p], ss["S_yy"][p], n,
                                                 M_a, Sigma_a, Sigma)
            assert closed == pytest.approx(dense, rel=1e-10, abs=1e-9)


def test_closed_form_equals_monte_carlo_integral():
    """Tiny case (2 points, 2 impacts each, diagonal Sigma_a): E_{a ~ N(M, Sigma_a)} p(y | a)."""
    rng = np.random.default_rng(2)
    df, _ = simulate_table(3, 2, seed=5)
    imp = D.select_impacts(df)
    ss = D.sufficient_statistics(imp)
    M_a = np.array([0.6, 0.05, -0.1, 0.05, -0.45, 0.02, 0.25, 0.05, 0.3])
    Sigma_a = np.diag(np.full(9, 0.03 ** 2))
    Sigma = np.diag([0.5, 0.4, 0.6]) ** 2
    a = rng.multivariate_normal(M_a, Sigma_a, size=400_000)
    for p in range(2):
        rows = imp.point_index == p
        resid = imp.y[rows][None, :, :] - np.einsum("src,kc->skr", a.reshape(-1, 3, 3), imp.x[rows])
        ll = stats.multivariate_normal(np.zeros(3), Sigma).logpdf(resid).sum(axis=1)
        m = ll.max()
        w = np.exp(ll - m)
        mc = m + np.log(w.mean())
        mc_se = w.std() / w.mean() / np.sqrt(len(w))           # delta method, on the log scale
        closed = marginal_loglik_closed_form(ss["S_xx"][p], ss["S_yx"][p], ss["S_yy"][p], int(rows.sum()),
                                             M_a, Sigma_a, Sigma)
        assert abs(closed - mc) < 5 * mc_se + 1e-3, (closed, mc, mc_se)


def test_design_groups_follow_the_incident_conditions():
    """Same multiset of V_in (any order) -> same group and bitwise-equal S_xx; else its own group."""
    df, _ = simulate_table(4, np.array([12, 12, 12, 5]), seed=1, design="grid")
    # shuffle the impacts of point 1: its design is the same set in another order
    rows = df.index[df["point"] == 1]
    df.loc[rows] = df.loc[rows].sample(frac=1.0, random_state=0).to_numpy()
    imp = D.select_impacts(df)
    design, S_xx = D.design_groups(imp)
    assert design.tolist() == [1, 1, 1, 2]
    assert np.array_equal(S_xx[0], S_xx[1]) and np.array_equal(S_xx[0], S_xx[2])
    np.testing.assert_allclose(S_xx, D.sufficient_statistics(imp)["S_xx"], rtol=1e-12)
    rnd = D.marginal_data(D.select_impacts(simulate_table(5, 10, seed=2)[0]))
    assert rnd["K"] == 5 and rnd["design"].tolist() == [1, 2, 3, 4, 5]
    with pytest.raises(InputError):
        simulate_table(3, 4, design="latin")


def test_numpy_conditional_draws_follow_the_conditional():
    """rockpipe.bouncing.marginal (the default A_p draws): conditional mean/covariance and
    marginal log-likelihood equal the closed forms, for grouped and single-point designs."""
    from rockpipe.bouncing.marginal import conditional_draws, covariances
    rng = np.random.default_rng(7)
    df, _ = simulate_table(5, np.array([12, 12, 12, 2, 30]), seed=13, design="grid")
    d = D.marginal_data(D.select_impacts(df))
    M_a, Sigma_a, Sigma = random_hyper(rng)
    tau, sig = np.sqrt(np.diag(Sigma_a)), np.sqrt(np.diag(Sigma))
    L_a, L_e = np.linalg.cholesky(Sigma_a / np.outer(tau, tau)), np.linalg.cholesky(Sigma / np.outer(sig, sig))
    n_draws = 6000
    rep = lambda x: np.broadcast_to(x, (n_draws, *np.shape(x))).copy()  # noqa: E731
    cov = covariances(rep(tau), rep(L_a), rep(sig), rep(L_e))
    np.testing.assert_allclose(cov["Sigma_a"][0], Sigma_a, atol=1e-12)
    np.testing.assert_allclose(cov["Sigma"][0], Sigma, atol=1e-12)
    a, ll = conditional_draws(rep(M_a), rep(tau), rep(L_a), rep(sig), rep(L_e), d["S_xx"], d["S_yx"], d["S_yy"],
                              d["n"], d["design"], np.random.default_rng(1))
    for p in range(d["P"]):
        mean, cv = conditional(d["S_xx"][p], d["S_yx"][p], M_a, Sigma_a, Sigma)
        sd = np.sqrt(np.diag(cv))
        z = (a[:, p].mean(0) - mean) / (sd / np.sqrt(n_draws))
        assert np.all(np.abs(z) < 4.5), (p, z)
        np.testing.assert_allclose(np.cov(a[:, p].T), cv, rtol=0.1, atol=0.1 * np.outer(sd, sd).max())
        np.testing.assert_allclose(ll[:, p], marginal_loglik_closed_form(
            d["S_xx"][p], d["S_yx"][p], d["S_yy"][p], int(d["n"][p]), M_a, Sigma_a, Sigma), rtol=1e-9)
    # same seed, same numbers
    a2, _ = conditional_draws(rep(M_a)[:50], rep(tau)[:50], rep(L_a)[:50], rep(sig)[:50], rep(L_e)[:50],
                              d["S_xx"], d["S_yx"], d["S_yy"], d["n"], d["design"], np.random.default_rng(1),
                              chunk=7)
    np.testing.assert_array_equal(a2, a[:50])


def test_marginal_model_name_and_parametrization():
    from rockpipe.bouncing import fit_bouncing_model
    from rockpipe.bouncing.fit import DIAGNOSTIC_VARS, MODELS
    assert "marginal" in MODELS and "marginal" in DIAGNOSTIC_VARS
    df, _ = simulate_table(4, 5)
    with pytest.raises(InputError) as err:
        fit_bouncing_model(df, model="marginal", parametrization="centred")
    assert err.value.parameter == "parametrization"


# ------------------------------------------------------------------ Stan

PRIORS = FIXED_PRIORS
P_SMALL = 4


def _hyper_from(model, u):
    c = model.constrain_pars(list(u), include_tparams=False, include_gqs=False)
    names = [("M_a", 9), ("tau_a", 9), ("L_a", 81), ("sigma", 3), ("L_e", 9)]
    out, i = {}, 0
    for name, size in names:
        out[name] = np.asarray(c[i:i + size])
        i += size
    # constrain_pars returns column-major matrices
    L_a = out["L_a"].reshape(9, 9, order="F")
    L_e = out["L_e"].reshape(3, 3, order="F")
    Sigma_a = (out["tau_a"][:, None] * L_a) @ (out["tau_a"][:, None] * L_a).T
    Sigma = (out["sigma"][:, None] * L_e) @ (out["sigma"][:, None] * L_e).T
    return out["M_a"], Sigma_a, Sigma


@pytest.fixture(scope="module")
def models(pystan_ok):
    # d1, d2: random incident conditions (one design group per point), with
    # points of 2 and 3 impacts (the whitened per-point form) and more;
    # d3: the campaign design (same grid at every point): a group of three
    # regular points, a group of two irregular ones (2 impacts) and one alone.
    df1, _ = simulate_table(P_SMALL, np.array([3, 6, 10, 25]), seed=11)
    df2, _ = simulate_table(P_SMALL, np.array([2, 8, 8, 40]), seed=12)
    df3, _ = simulate_table(6, np.array([12, 12, 12, 2, 2, 30]), seed=13, design="grid")
    d1, d2, d3 = (D.marginal_data(D.select_impacts(df), PRIORS, generate_A=True) for df in (df1, df2, df3))
    assert d1["K"] == P_SMALL and d3["K"] == 3
    return {"d1": d1, "d2": d2, "d3": d3, "m1": build("hierarchical_marginal", d1),
            "m2": build("hierarchical_marginal", d2), "m3": build("hierarchical_marginal", d3),
            "c1": build("hierarchical_suffstat", D.suffstat_data(D.select_impacts(df1), PRIORS))}


def test_marginal_rejects_an_inconsistent_design(models):
    """Points put in one group with different S_xx: transformed data refuses the data."""
    from rockpipe.bouncing.backends import BackendError, build_pystan, program_code
    d = dict(models["d1"], K=1, design=np.ones(P_SMALL, dtype=int))
    with pytest.raises((BackendError, RuntimeError, ValueError), match="design"):
        m = build_pystan(program_code("hierarchical_marginal"), d)
        m.log_prob(np.zeros(60).tolist())


def _numpy_total(d, M_a, Sigma_a, Sigma):
    return sum(marginal_loglik_closed_form(d["S_xx"][p], d["S_yx"][p], d["S_yy"][p], int(d["n"][p]),
                                           M_a, Sigma_a, Sigma) for p in range(d["P"]))


def test_stan_marginal_log_density_matches_numpy(models):
    """lp(theta; data1) - lp(theta; data2) = numpy closed form difference (priors cancel)."""
    rng = np.random.default_rng(3)
    for a, b in (("1", "2"), ("3", "2")):          # random designs; grouped (grid) design
        ma, mb = models["m" + a], models["m" + b]
        for _ in range(6):
            u = rng.normal(0, 0.6, 60)
            u[9:18] = rng.normal(-2.0, 0.5, 9)          # log tau_a around 0.14
            M_a, Sigma_a, Sigma = _hyper_from(ma, u)
            expected = (_numpy_total(models["d" + a], M_a, Sigma_a, Sigma)
                        - _numpy_total(models["d" + b], M_a, Sigma_a, Sigma))
            got = ma.log_prob(u.tolist()) - mb.log_prob(u.tolist())
            assert got == pytest.approx(expected, rel=1e-8, abs=1e-7), (a, b)
            ga, gb = np.asarray(ma.grad_log_prob(u.tolist())), np.asarray(mb.grad_log_prob(u.tolist()))
            assert np.all(np.isfinite(ga)) and np.all(np.isfinite(gb))


def test_bayes_rule_links_marginal_and_centred_programs(models):
    """log p_c(theta, a) - log p_m(theta) = sum_p log N(a_p | cond. mean, cond. cov), for any a."""
    m1, c1, d = models["m1"], models["c1"], models["d1"]
    rng = np.random.default_rng(4)
    for _ in range(6):
        u = rng.normal(0, 0.6, 60)
        u[9:18] = rng.normal(-2.0, 0.5, 9)
        M_a, Sigma_a, Sigma = _hyper_from(m1, u)
        a = M_a + rng.normal(0, 0.2, (P_SMALL, 9))
        # centred unconstrained order: M_a, tau_a, L_a (36), a (P*9), sigma, L_e
        uc = np.concatenate([u[:54], a.reshape(-1), u[54:]])
        # `a ~ multi_normal_cholesky(...)` in the centred program drops -9/2 log(2 pi) per point
        lhs = c1.log_prob(uc.tolist()) - m1.log_prob(u.tolist()) - P_SMALL * 4.5 * np.log(2 * np.pi)
        rhs = 0.0
        for p in range(P_SMALL):
            mean, cov = conditional(d["S_xx"][p], d["S_yx"][p], M_a, Sigma_a, Sigma)
            rhs += stats.multivariate_normal(mean, cov).logpdf(a[p])
        assert lhs == pytest.approx(rhs, rel=1e-7, abs=1e-6)


@pytest.mark.parametrize("which", ["1", "3"])
def test_generated_a_follow_the_conditional(models, which):
    """fixed_param at one theta: the drawn a_p have the conditional mean and covariance;
    log_lik_point is the marginal log-likelihood (random and grouped designs)."""
    m1, d = models["m" + which], models["d" + which]
    u = np.zeros(60)
    u[9:18] = -2.0
    M_a, Sigma_a, Sigma = _hyper_from(m1, u)
    c = m1.constrain_pars(u.tolist(), include_tparams=False, include_gqs=False)
    init = {"M_a": list(c[:9]), "tau_a": list(c[9:18]),
            "L_a": np.asarray(c[18:99]).reshape(9, 9, order="F").tolist(),
            "sigma": list(c[99:102]), "L_e": np.asarray(c[102:111]).reshape(3, 3, order="F").tolist()}
    fit = m1.fixed_param(num_chains=1, num_samples=4000, init=[init])
    a = np.asarray(fit["a"])                       # (P, 9, draws)
    ll = np.asarray(fit["log_lik_point"])          # (P, draws)
    for p in range(d["P"]):
        mean, cov = conditional(d["S_xx"][p], d["S_yx"][p], M_a, Sigma_a, Sigma)
        sd = np.sqrt(np.diag(cov))
        z = (a[p].mean(axis=-1) - mean) / (sd / np.sqrt(a.shape[-1]))
        assert np.all(np.abs(z) < 4.5), z
        np.testing.assert_allclose(a[p].std(axis=-1), sd, rtol=0.08)
        np.testing.assert_allclose(ll[p], marginal_loglik_closed_form(
            d["S_xx"][p], d["S_yx"][p], d["S_yy"][p], int(d["n"][p]), M_a, Sigma_a, Sigma), rtol=1e-8)


@pytest.mark.slow
def test_marginal_and_centred_posteriors_agree(pystan_ok):
    from rockpipe.bouncing import fit_bouncing_model
    df, _ = simulate_table(20, 30, seed=8)
    kw = dict(chains=4, warmup=500, draws=500, seed=3, on_failure="warn", backend="pystan")
    c = fit_bouncing_model(df, parametrization="centred", **kw)
    m = fit_bouncing_model(df, model="marginal", **kw)
    assert m.attrs["parametrization"] == "marginal"
    assert m.posterior["A"].dims == c.posterior["A"].dims
    assert m.log_likelihood["V_re"].dims == ("chain", "draw", "point")
    import arviz as az
    for name in ("M_a", "tau_a", "sigma", "A"):
        pc, pm = c.posterior[name], m.posterior[name]
        diff = np.abs(pc.mean(("chain", "draw")).values - pm.mean(("chain", "draw")).values)
        # MC standard error of the difference of the two posterior means
        se = np.sqrt(az.mcse(c, var_names=[name])[name].values ** 2 + az.mcse(m, var_names=[name])[name].values ** 2)
        assert (diff < 4.5 * se + 1e-4).all(), (name, diff.max(), se.max())
    report = json.loads(m.attrs["diagnostics"])
    assert report["divergences"] == 0


def test_marginal_fit_recovers_parameters_and_draws_A_reproducibly(pystan_ok):
    """Fast end-to-end fit of the marginal model (campaign design, 30 points x 40 impacts):
    true M_a, tau_a, sigma inside their 90% intervals at the expected rate; A_p near the truth;
    the numpy A_p draws are reproducible from the recorded seed."""
    from bouncing_data import in_interval
    from rockpipe.bouncing import fit_bouncing_model
    sim = simulated(30, 40, seed=102, design="grid")
    kw = dict(model="marginal", chains=2, warmup=300, draws=400, seed=7, backend="pystan", on_failure="warn")
    idata = fit_bouncing_model(sim["table"], **kw)
    post, true = idata.posterior, sim["true"]
    inside = np.concatenate([in_interval(post, n, true[n]) for n in ("M_a", "tau_a", "sigma")])
    assert inside.mean() >= 0.8, inside
    err = np.abs(post["A"].mean(("chain", "draw")).values - true["A"])
    assert np.median(err) < 0.05
    assert post["A"].dims == ("chain", "draw", "point", "row", "col")
    assert idata.log_likelihood["V_re"].dims == ("chain", "draw", "point")
    assert idata.attrs["A_draws"] == "numpy" and json.loads(idata.attrs["A_draw_seed"])[0] == 7
    np.testing.assert_allclose(post["Sigma_a"].values, post["Sigma_a"].values.swapaxes(-1, -2))
    report = json.loads(idata.attrs["diagnostics"])
    assert report["divergences"] == 0
    # Same seed -> same numbers (httpstan returns the cached NUTS draws; A is redrawn in numpy).
    again = fit_bouncing_model(sim["table"], **kw)
    np.testing.assert_array_equal(again.posterior["A"].values, post["A"].values)
    with pytest.raises(InputError):
        fit_bouncing_model(sim["table"], model="marginal", marginal_A="R")
