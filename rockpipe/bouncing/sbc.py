"""Simulation-based calibration (SBC) of the bouncing-model programs.

Talts, Betancourt, Simpson, Vehtari, Gelman (2018), "Validating Bayesian
inference algorithms with simulation-based calibration", arXiv:1804.06788.
Draw parameters theta~ from the prior, simulate a data set from them, fit it,
and record the rank of theta~ among L (nearly independent) posterior draws.
If the program and the sampler are right, every rank is uniform on
{0, ..., L}; a bias, an over- or under-dispersed posterior shows as a slope,
a U or a hump in the histogram of the ranks.

* :func:`lkj_corr_cholesky_draw` -- the LKJ prior of the programs, in numpy.
* :func:`draw_prior` -- (M_a, tau_a, Omega_a, sigma, Omega) from
  :class:`~rockpipe.bouncing.data.Priors`.
* :func:`rank_statistic`, :func:`thin`, :func:`rank_uniformity` -- the rank
  machinery (tested on an exact conjugate posterior, without Stan).
* :class:`SBC` runs the loop and returns an :class:`SBCResult`.

Every random draw comes from ``numpy.random.default_rng(seed)`` (data) or
the NUTS seed ``seed + 1 + i`` of replication ``i``; both are recorded.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from ..checks import check_range
from ..errors import InputError
from .data import Priors
from .simulate import COEFFICIENTS, TrueParameters, simulate_table

log = logging.getLogger(__name__)


def lkj_corr_cholesky_draw(K: int, eta: float, rng: np.random.Generator) -> np.ndarray:
    """Cholesky factor of a K x K correlation matrix drawn from LKJ(eta).

    Onion method (Lewandowski, Kurowicka, Joe 2009, section 3.2): the new row
    k of the factor is w = sqrt(y) u with u uniform on the sphere of R^k and
    y ~ Beta(k/2, beta_k), beta decreasing by 1/2 per row from
    eta + (K-2)/2. Each off-diagonal correlation then has
    (r + 1)/2 ~ Beta(eta - 1 + K/2, eta - 1 + K/2).
    """
    check_range("K", K, 1, integer=True)
    check_range("eta", eta, 0.0, low_open=True, high_open=True)
    L = np.zeros((K, K))
    L[0, 0] = 1.0
    if K == 1:
        return L
    beta = eta + (K - 2) / 2
    r12 = 2 * rng.beta(beta, beta) - 1
    L[1, 0], L[1, 1] = r12, np.sqrt(1 - r12 ** 2)
    for k in range(2, K):
        beta -= 0.5
        y = rng.beta(k / 2, beta)
        u = rng.normal(size=k)
        u /= np.linalg.norm(u)
        L[k, :k] = np.sqrt(y) * u
        L[k, k] = np.sqrt(1 - y)
    return L


def draw_prior(priors: Priors, rng: np.random.Generator) -> TrueParameters:
    """One draw of (M_a, tau_a, Omega_a, sigma, Omega) from the programs' priors.

    ``priors.sigma_prior_sd`` must be a number: the default (``None``, taken
    from the data) would make the prior depend on the data it generates.
    """
    if priors.sigma_prior_sd is None:
        raise InputError("sigma_prior_sd", None, "a positive number for SBC (the prior must not depend on the data)")
    M_a = rng.normal(np.asarray(priors.M_a_prior_mean, dtype=float), priors.M_a_prior_sd)
    tau_a = np.abs(rng.normal(0.0, priors.tau_a_prior_sd, 9))
    sigma = np.abs(rng.normal(0.0, priors.sigma_prior_sd, 3))
    La = lkj_corr_cholesky_draw(9, priors.lkj_eta_a, rng)
    Le = lkj_corr_cholesky_draw(3, priors.lkj_eta, rng)
    return TrueParameters(M_a=M_a, tau_a=tau_a, Omega_a=La @ La.T, sigma=sigma, Omega=Le @ Le.T)


def thin(draws: np.ndarray, n: int) -> np.ndarray:
    """``n`` draws taken at even spacing from ``draws`` (first axis: draw, chains flattened)."""
    draws = np.asarray(draws)
    check_range("n", n, 1, len(draws), integer=True, note="at most the number of draws")
    idx = np.floor(np.arange(n) * len(draws) / n).astype(int)
    return draws[idx]


def rank_statistic(true_value: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """Rank of ``true_value`` among ``draws`` (axis 0): the number of draws below it, 0..L."""
    return (np.asarray(draws) < np.asarray(true_value)[None]).sum(axis=0)


def rank_uniformity(ranks: np.ndarray, L: int, bins: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Chi-square test that ranks in {0..L} are uniform, per column.

    The L + 1 rank values are grouped into ``bins`` bins of equal width
    ((L + 1) must be a multiple of ``bins``, so every bin has the same
    probability). Returns (chi-square statistic, p-value) per column of
    ``ranks`` (replications x quantities).
    """
    ranks = np.asarray(ranks)
    if ranks.ndim == 1:
        ranks = ranks[:, None]
    _check_bins(bins, L)
    if ranks.min() < 0 or ranks.max() > L:
        raise InputError("ranks", (int(ranks.min()), int(ranks.max())), f"integers in 0..{L}")
    width = (L + 1) // bins
    counts = np.stack([np.bincount(r // width, minlength=bins) for r in ranks.T.astype(int)], axis=1)
    expected = len(ranks) / bins
    chi2 = ((counts - expected) ** 2 / expected).sum(axis=0)
    return chi2, stats.chi2.sf(chi2, bins - 1)


def _check_bins(bins: int, L: int) -> None:
    """Every histogram bin must hold the same number of rank values: ``bins`` divides ``L + 1``."""
    check_range("bins", bins, 1, L + 1, integer=True, note="at most L + 1")
    if (L + 1) % bins:
        raise InputError("bins", bins, f"a divisor of L + 1 = {L + 1}")


#: Quantities whose ranks :class:`SBC` records, as (name, index) into the posterior.
DEFAULT_QUANTITIES = (("M_a", (0,)), ("M_a", (4,)), ("M_a", (6,)), ("tau_a", (0,)), ("tau_a", (8,)),
                      ("Sigma_a", (0, 8)), ("sigma", (0,)), ("sigma", (2,)))


@dataclass
class SBCResult:
    """Ranks of an SBC run and their uniformity tests.

    Attributes
    ----------
    quantities : list of str
        Names such as ``M_a[a_xx]``.
    ranks : ndarray (replications, quantities)
        Rank of the true value among ``L`` thinned posterior draws, 0..L.
    L : int
    chi2, p_value : ndarray (quantities,)
        Chi-square uniformity test of each column (``bins`` bins).
    bins : int
    seeds : dict
        ``data_seed`` and the NUTS seeds of the replications.
    min_ess : ndarray (replications,)
        Smallest bulk ESS over the ranked quantities in each fit.
    divergences : ndarray (replications,)
    """

    quantities: list
    ranks: np.ndarray
    L: int
    chi2: np.ndarray
    p_value: np.ndarray
    bins: int
    seeds: dict = field(default_factory=dict)
    min_ess: np.ndarray = field(default_factory=lambda: np.zeros(0))
    divergences: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


@dataclass
class SBC:
    """Simulation-based calibration of a bouncing-model program.

    Parameters
    ----------
    n_points, n_impacts, design
        Size and design of each simulated table (:func:`simulate_table`).
    priors : Priors
        Prior of the fit *and* of the simulation (``sigma_prior_sd`` set).
    model : str
        ``fit_bouncing_model`` model ("marginal" by default).
    replications, L, bins
        Number of simulated data sets; thinned draws per fit (ranks 0..L);
        histogram bins of the uniformity test.
    chains, warmup, draws
        NUTS settings of each fit; ``chains * draws`` must be >= L.
    seed : int
        Data seed; replication i uses NUTS seed ``seed + 1 + i``.
    """

    n_points: int = 8
    n_impacts: int = 20
    design: str = "grid"
    priors: Priors = field(default_factory=lambda: Priors(M_a_prior_sd=0.5, tau_a_prior_sd=0.2,
                                                          sigma_prior_sd=0.5))
    model: str = "marginal"
    replications: int = 100
    L: int = 99
    bins: int = 10
    chains: int = 2
    warmup: int = 200
    draws: int = 200
    seed: int = 20180416
    backend: str = "pystan"
    quantities: tuple = DEFAULT_QUANTITIES

    def validate(self) -> None:
        """Check the sizes, counts and seed (:class:`~rockpipe.errors.InputError` naming the bad one).

        Run by :meth:`run` before the first fit, so that a bad setting fails at once rather than after
        hours of sampling.
        """
        for name in ("n_points", "n_impacts", "replications", "L", "chains"):
            check_range(name, getattr(self, name), 1, integer=True)
        check_range("warmup", self.warmup, 0, integer=True)
        check_range("seed", self.seed, 0, integer=True)
        _check_bins(self.bins, self.L)
        check_range("draws", self.draws, math.ceil(self.L / self.chains), integer=True,
                    note=f"L / chains = {self.L / self.chains:g}, so that L draws can be thinned from them")

    def run(self) -> SBCResult:
        self.validate()
        from .fit import fit_bouncing_model

        rng = np.random.default_rng(self.seed)
        names = [f"{v}[{','.join(COEFFICIENTS[i] if v != 'sigma' else 'xyw'[i] for i in idx)}]"
                 for v, idx in self.quantities]
        ranks = np.zeros((self.replications, len(self.quantities)), dtype=int)
        min_ess = np.zeros(self.replications)
        divergences = np.zeros(self.replications, dtype=int)
        for i in range(self.replications):
            truth = draw_prior(self.priors, rng)
            table, true = simulate_table(self.n_points, self.n_impacts, truth=truth,
                                         seed=int(rng.integers(2 ** 31)), design=self.design)
            idata = fit_bouncing_model(table, model=self.model, chains=self.chains, warmup=self.warmup,
                                       draws=self.draws, seed=self.seed + 1 + i, backend=self.backend,
                                       priors=self.priors, on_failure="ignore")
            post = idata.posterior
            for j, (var, idx) in enumerate(self.quantities):
                values = post[var].values.reshape(-1, *post[var].shape[2:])[(slice(None), *idx)]
                ranks[i, j] = rank_statistic(true[var][idx], thin(values, self.L))
            report = json.loads(idata.attrs["diagnostics"])
            divergences[i] = int(report.get("divergences", 0))
            min_ess[i] = float(report.get("ess_bulk", np.nan))
            log.info("SBC replication %d/%d: ranks %s", i + 1, self.replications, ranks[i].tolist())
        chi2, p = rank_uniformity(ranks, self.L, self.bins)
        return SBCResult(quantities=names, ranks=ranks, L=self.L, chi2=chi2, p_value=p, bins=self.bins,
                         seeds={"data_seed": self.seed,
                                "nuts_seeds": [self.seed + 1 + i for i in range(self.replications)]},
                         min_ess=min_ess, divergences=divergences)
