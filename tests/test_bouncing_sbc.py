"""Simulation-based calibration (rockpipe.bouncing.sbc; Talts et al. 2018).

Fast tests check the rank machinery without Stan, on a conjugate normal
model whose posterior is known exactly: the uniformity test must accept
ranks from the exact posterior and reject a biased or a too narrow one. The
@slow test runs SBC of the marginal program (the fast model) on small
simulated tables.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from bouncing_data import require_pystan
from rockpipe.bouncing.data import Priors
from rockpipe.bouncing.sbc import (SBC, draw_prior, lkj_corr_cholesky_draw, rank_statistic, rank_uniformity,
                                   thin)
from rockpipe.errors import InputError

#: Per-quantity significance level of the uniformity tests. With the 8
#: quantities of the slow test the chance that a correct program fails is
#: <= 8 x 0.001 (Bonferroni).
ALPHA = 1e-3


def conjugate_ranks(rng, replications=600, L=99, n_obs=5, shift=0.0, scale=1.0):
    """Ranks of theta~ among L draws of the (possibly wrong) posterior of a conjugate normal model.

    theta ~ N(0, 1), y_1..n ~ N(theta, 1) -> theta | y ~ N(sum(y)/(n+1), 1/(n+1)).
    ``shift`` (in posterior sd's) and ``scale`` distort the posterior.
    """
    theta = rng.normal(size=replications)
    y = theta[:, None] + rng.normal(size=(replications, n_obs))
    mean, sd = y.sum(axis=1) / (n_obs + 1), np.sqrt(1 / (n_obs + 1))
    draws = mean[None] + shift * sd + scale * sd * rng.normal(size=(L, replications))
    return rank_statistic(theta, draws)


def test_ranks_of_the_exact_posterior_are_uniform():
    rng = np.random.default_rng(1)
    ranks = conjugate_ranks(rng)
    assert ranks.min() >= 0 and ranks.max() <= 99
    chi2, p = rank_uniformity(ranks, L=99, bins=10)
    assert p[0] > ALPHA, (chi2, p)


@pytest.mark.parametrize("shift, scale", [(0.5, 1.0), (0.0, 0.6), (0.0, 1.6)])
def test_wrong_posteriors_are_detected(shift, scale):
    """Biased, over-confident and under-confident posteriors all fail the test."""
    rng = np.random.default_rng(2)
    chi2, p = rank_uniformity(conjugate_ranks(rng, shift=shift, scale=scale), L=99, bins=10)
    assert p[0] < 1e-6, (shift, scale, chi2, p)


def test_rank_helpers():
    draws = np.arange(10.0)[:, None] * np.ones((1, 2))
    np.testing.assert_array_equal(rank_statistic(np.array([-1.0, 4.5]), draws), [0, 5])
    np.testing.assert_array_equal(thin(np.arange(100), 4), [0, 25, 50, 75])
    with pytest.raises(InputError):
        thin(np.arange(5), 6)
    with pytest.raises(InputError):
        rank_uniformity(np.array([0, 3]), L=99, bins=7)          # 100 values do not split into 7 bins
    with pytest.raises(InputError):
        rank_uniformity(np.array([0, 100]), L=99, bins=10)       # rank out of range


def test_rank_helpers_name_the_bad_argument():
    with pytest.raises(InputError, match=r"n = 6 .*an integer in \[1, 5\] \(at most the number of draws\)"):
        thin(np.arange(5), 6)
    with pytest.raises(InputError, match="bins = 7 .*a divisor of L \\+ 1 = 100"):
        rank_uniformity(np.array([0, 3]), L=99, bins=7)
    with pytest.raises(InputError, match=r"eta = 0.0 .*> 0.0"):
        lkj_corr_cholesky_draw(3, 0.0, np.random.default_rng(0))
    with pytest.raises(InputError, match=r"K = 0 .*an integer >= 1"):
        lkj_corr_cholesky_draw(0, 1.0, np.random.default_rng(0))


@pytest.mark.parametrize("kwargs, parameter, allowed", [
    ({"replications": 0}, "replications", "an integer >= 1"),
    ({"L": 2.5}, "L", "an integer >= 1"),
    ({"bins": 7}, "bins", "a divisor of L + 1 = 100"),
    ({"bins": 200}, "bins", "an integer in [1, 100]"),
    ({"chains": 2, "draws": 49}, "draws", "an integer >= 50"),
    ({"warmup": -1}, "warmup", "an integer >= 0"),
    ({"seed": "1"}, "seed", "an integer >= 0"),
])
def test_sbc_settings_fail_before_any_fit(kwargs, parameter, allowed):
    """A bad setting is reported by run() at once (no Stan needed), not after the replications."""
    SBC().validate()
    with pytest.raises(InputError) as err:
        SBC(**kwargs).run()
    assert err.value.parameter == parameter and allowed in err.value.allowed


def test_lkj_draws_have_the_lkj_marginals():
    """Off-diagonal r of LKJ(eta) in K dims: (r + 1)/2 ~ Beta(eta - 1 + K/2, eta - 1 + K/2)."""
    rng = np.random.default_rng(3)
    K, eta = 9, 2.0
    C = np.array([(lambda L: L @ L.T)(lkj_corr_cholesky_draw(K, eta, rng)) for _ in range(3000)])
    np.testing.assert_allclose(np.diagonal(C, axis1=1, axis2=2), 1.0, atol=1e-12)
    b = eta - 1 + K / 2
    for i, j in ((1, 0), (8, 0), (8, 7), (4, 2)):
        assert stats.kstest((C[:, i, j] + 1) / 2, stats.beta(b, b).cdf).pvalue > ALPHA, (i, j)


def test_draw_prior_needs_a_fixed_sigma_scale():
    rng = np.random.default_rng(4)
    with pytest.raises(InputError) as err:
        draw_prior(Priors(), rng)
    assert err.value.parameter == "sigma_prior_sd"
    t = draw_prior(Priors(sigma_prior_sd=0.5), rng)
    assert t.M_a.shape == (9,) and (t.tau_a >= 0).all() and (t.sigma >= 0).all()
    np.linalg.cholesky(t.Sigma_a + 1e-12 * np.eye(9))
    np.testing.assert_allclose(np.diag(t.Omega_a), 1.0)


@pytest.mark.slow
def test_sbc_of_the_marginal_model():
    """Ranks of 8 quantities (M_a, tau_a, Sigma_a, sigma entries) uniform over 100 simulated tables.

    Tables of 10 points x 20 impacts (campaign design), priors narrowed
    (M_a sd 0.5, tau_a sd 0.2, sigma sd 0.5) so that the simulated rebounds
    stay physical; 2 chains x (200 + 200) per fit, L = 99 thinned draws,
    10 bins, chi-square test at ALPHA per quantity. Data seed 20180416,
    NUTS seed 20180417 + i (recorded in the result).
    """
    require_pystan()
    result = SBC(n_points=10, n_impacts=20, replications=100, L=99, bins=10, chains=2, warmup=200,
                 draws=200, seed=20180416).run()
    print("SBC ranks chi2:", dict(zip(result.quantities, np.round(result.chi2, 1))))
    print("SBC p-values:", dict(zip(result.quantities, np.round(result.p_value, 4))))
    print("divergences per fit: total", int(result.divergences.sum()), "min ESS_bulk",
          float(np.nanmin(result.min_ess)))
    assert result.seeds["data_seed"] == 20180416 and len(result.seeds["nuts_seeds"]) == 100
    assert (result.p_value > ALPHA).all(), dict(zip(result.quantities, result.p_value))
