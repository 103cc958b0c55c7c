"""Model it: parameter estimate of a mechanism, PSIS-LOO comparison and distributional distances.

* :func:`profile_estimate`: the mechanism's parameter from a grid of
  simulations, each scored by the synthetic-likelihood deviance
  ``chi2(theta)`` (:func:`rockpipe.diagnose.locate.chi2_discrepancy`); the
  estimate is the vertex of a parabola through the grid minimum and its two
  neighbours, the 95 % interval the range where ``chi2 <= chi2_min + 3.84``
  (linear interpolation between grid points).
* :func:`loo_compare`: PSIS-LOO (``arviz.loo`` / ``arviz.compare``) of two
  pointwise log-likelihood matrices (draws x observations) of the same
  observations.
* :func:`kde_log_likelihood`: the pointwise log predictive density of each
  observation under bootstrap draws of a simulated sample (one Gaussian KDE
  of the whole sample, bootstrap weights per draw).
* :func:`energy_distances`: energy distance per component (scipy).
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
from scipy import stats

log = logging.getLogger(__name__)

#: chi-square quantile of a 95 % one-parameter interval.
CHI2_95 = 3.841


def smoothed_profile(values, chi2, allowed, points: int = 401) -> dict | None:
    """95 % interval of a parameter from a quadratic through its deviance grid, widened by the grid's noise.

    Where every grid value is simulated on new realisations (the impact level's porosity rebuilds the
    beds for each value), the deviance jumps from value to value by the realisation lottery and the
    raw profile (:func:`profile_estimate`) holds the one lucky value. Here a least-squares quadratic
    carries the trend; its residual rms ``s`` [-] is the noise of one grid deviance, and the interval
    keeps every value whose smoothed deviance is within ``3.84 + 2 s`` of the smoothed minimum.

    Parameters
    ----------
    values, chi2 : array_like
        Evaluated parameter values [units of the parameter], increasing, and their deviances [-]. A
        value whose deviance repeats its neighbour's exactly (simulated on the same realisations)
        counts once.
    allowed : (float, float)
        Allowed range [units]; the interval is searched over the evaluated range within it.
    points : int
        Resolution of the search.

    Returns
    -------
    dict or None
        ``estimate`` (smoothed minimum), ``low``, ``high`` [units], ``noise_sd`` ``s`` [-]; None with
        fewer than 4 distinct deviances.

    Examples
    --------
    A noiseless parabola: the chi-square rule alone.

    >>> r = smoothed_profile([0.0, 1.0, 2.0, 3.0, 4.0], [5.0, 2.0, 1.0, 2.0, 5.0], (0.0, 4.0))
    >>> round(r["estimate"], 3), round(r["noise_sd"], 6), round(r["low"], 2), round(r["high"], 2)
    (2.0, 0.0, 0.05, 3.95)
    """
    x = np.asarray(values, float)
    y = np.asarray(chi2, float)
    keep = np.r_[True, np.abs(np.diff(y)) > 1e-9]   # neighbours on the same realisations count once
    x, y = x[keep], y[keep]
    if len(x) < 4:
        return None
    coef = np.polyfit(x, y, 2)
    resid = y - np.polyval(coef, x)
    s = float(np.sqrt(np.sum(resid ** 2) / (len(x) - 3)))
    lo_a, hi_a = allowed
    g = np.linspace(max(x.min(), lo_a), min(x.max(), hi_a), points)
    q = np.polyval(coef, g)
    inside = g[q <= q.min() + CHI2_95 + 2.0 * s]
    return {"estimate": float(g[int(np.argmin(q))]), "low": float(inside.min()), "high": float(inside.max()),
            "noise_sd": s}


def profile_estimate(values, chi2, allowed) -> dict:
    """Estimate and 95 % interval of a parameter from its deviance on a grid.

    Parameters
    ----------
    values : array_like
        Parameter grid [units of the parameter], increasing.
    chi2 : array_like
        Deviance at each grid value [-].
    allowed : (float, float)
        Allowed range (the estimate is clipped to it).

    Returns
    -------
    dict
        estimate, low, high [units], chi2_min [-], at_edge (minimum on the first or last grid point).
    """
    x = np.asarray(values, float)
    y = np.asarray(chi2, float)
    i = int(np.argmin(y))
    est = x[i]
    if 0 < i < len(x) - 1:
        xs, ys = x[i - 1:i + 2], y[i - 1:i + 2]
        a, b, _ = np.polyfit(xs, ys, 2)
        if a > 0:
            est = float(np.clip(-b / (2 * a), xs[0], xs[-1]))
    level = y[i] + CHI2_95

    def crossing(j_in, j_out):
        # linear interpolation of where chi2 crosses `level` between an inside and an outside grid point
        y0, y1 = y[j_in], y[j_out]
        if y1 == y0:
            return x[j_out]
        return x[j_in] + (level - y0) / (y1 - y0) * (x[j_out] - x[j_in])

    lo_j = i
    while lo_j > 0 and y[lo_j - 1] <= level:
        lo_j -= 1
    low = crossing(lo_j, lo_j - 1) if lo_j > 0 else x[0]
    hi_j = i
    while hi_j < len(x) - 1 and y[hi_j + 1] <= level:
        hi_j += 1
    high = crossing(hi_j, hi_j + 1) if hi_j < len(x) - 1 else x[-1]
    lo_a, hi_a = allowed
    return {"estimate": float(np.clip(est, lo_a, hi_a)), "low": float(max(low, lo_a)),
            "high": float(min(high, hi_a)), "chi2_min": float(y[i]), "at_edge": bool(i in (0, len(x) - 1))}


def robust_log_density(log_predictive, log_broad, outlier: float):
    """``log((1 - eps) p + eps q)`` [log 1/units]: a predictive density mixed with a broad one.

    Both levels' PSIS-LOO predictives use it (:func:`kde_log_likelihood`,
    :meth:`rockpipe.diagnose.impact.ImpactLevel.log_likelihood`), so a recording far outside the
    simulated range, or a model that never reaches it, gets a finite, comparable density.

    Examples
    --------
    >>> import numpy as np
    >>> round(float(np.exp(robust_log_density(np.log(0.5), np.log(0.1), 0.01))), 6)
    0.496
    """
    return np.logaddexp(np.log1p(-outlier) + log_predictive, np.log(outlier) + log_broad)


def kde_log_likelihood(obs: np.ndarray, sim: np.ndarray, draws: int = 20, outlier: float = 0.01,
                       seed: int = 0, bootstrap: bool = True, resolution=None) -> np.ndarray:
    """Pointwise log predictive density of observations under bootstrap draws of a simulated sample.

    The predictive density is a Gaussian KDE of the whole simulated sample (Scott's bandwidth matrix
    ``n^(-2/(k+4)) cov``, fixed for every draw), mixed robustly as ``(1 - eps) KDE + eps N(mean, 4 cov)``
    (mean and covariance of observations and simulations pooled, so an observation far outside the
    simulated range, or a model that never reaches it, gets a finite, comparable density). The
    Monte Carlo uncertainty of the predictive stands in for posterior draws: draw ``t`` weights the
    simulated points by a multinomial bootstrap of the sample (``seed``).

    Why not one KDE per disjoint part of the sample (the earlier construction): the draws of PSIS-LOO
    are importance-weighted by ``1 / p_t(y_i)``, so ``elpd_i`` is close to the harmonic mean of the
    draws' densities, dominated by the worst draw. Parts of 150 points each give noisy KDEs with
    holes, and a narrow, peaked predictive (the stops of a dissipative run-out zone, the heights of
    rolling boulders at a line) was penalised for its parts' noise, not for its fit: on one
    zone-dissipation case the heights at a line *above* the zone, identical in distribution under
    both models, scored -1073 nats against the fitted model. Bootstrap draws of the whole sample
    with one bandwidth vary only by the Monte Carlo error, so ``elpd_loo`` is close to the log
    score of the full-sample predictive, and a better fit is not penalised.

    Parameters
    ----------
    obs : ndarray (n_obs, k)
        Observed values (k dimensions) [units of the quantities].
    sim : ndarray (n_sim, k)
        Simulated values.
    draws : int
        Number of bootstrap draws.
    outlier : float
        Weight ``eps`` of the broad component [-].
    seed : int
        Seed of the bootstrap weights.
    bootstrap : bool
        False: every draw is the KDE of the whole sample (equal weights).
    resolution : array_like (k,), optional
        Recording resolution of each dimension [units of the quantities], a Gaussian recording error
        of that standard deviation added to the kernel (a recording is known to its resolution only, so
        a simulated quantity nearly constant at that scale, such as the passing height of rolling
        boulders, does not become a spike whose sharpness decides the score).

    Returns
    -------
    ndarray (draws, n_obs)
        Log densities [log of 1 / units^k].
    """
    from scipy.special import logsumexp
    obs = np.asarray(obs, float)
    obs = obs[:, None] if obs.ndim == 1 else obs
    sim = np.asarray(sim, float)
    sim = sim.reshape(-1, obs.shape[1])
    sim = sim[np.isfinite(sim).all(1)]
    n_obs, k = obs.shape
    pooled = np.concatenate([obs, sim]) if len(sim) else obs
    cov = np.atleast_2d(np.cov(pooled.T)) if len(pooled) > 1 else np.eye(k)
    cov = 4.0 * cov + 1e-9 * np.eye(k)
    if resolution is not None:
        # the broad component must never be sharper than a kernel: where the recordings and the
        # simulation are all alike in one dimension (every boulder rolls past a line, height 0) a
        # broad covariance of 4 x their tiny spread was a spike worth log(0.01 x 10^4) per recording,
        # and a model without a single flying boulder there scored 212 nats above the forest that
        # made the recordings (seed 7717 case 14, line L60)
        cov = cov + np.diag(np.broadcast_to(np.asarray(resolution, float), (k,)) ** 2)
    broad = stats.multivariate_normal(pooled.mean(0), cov, allow_singular=True).logpdf(obs)
    broad = np.broadcast_to(np.atleast_1d(broad), (n_obs,))
    out = np.tile(broad + np.log(outlier), (draws, 1))
    m = len(sim)
    if m <= k + 1 or (resolution is None and np.any(sim.std(0) == 0)):
        return out
    h = np.atleast_2d(np.cov(sim.T)) * m ** (-2.0 / (k + 4))
    if resolution is not None:
        h = h + np.diag(np.broadcast_to(np.asarray(resolution, float), (k,)) ** 2)
    try:
        chol = np.linalg.cholesky(h)
    except np.linalg.LinAlgError:
        return out
    # log kernel of every (observation, simulated point) pair, in the whitened coordinates
    wo = np.linalg.solve(chol, obs.T).T
    ws = np.linalg.solve(chol, sim.T).T
    sq = (wo ** 2).sum(1)[:, None] + (ws ** 2).sum(1)[None, :] - 2.0 * wo @ ws.T
    logk = -0.5 * np.maximum(sq, 0.0) - 0.5 * k * np.log(2 * np.pi) - np.log(np.diag(chol)).sum()
    rng = np.random.default_rng(seed)
    for t in range(draws):
        wgt = rng.multinomial(m, np.full(m, 1.0 / m)) / m if bootstrap else np.full(m, 1.0 / m)
        dens = logsumexp(logk, b=wgt[None, :], axis=1)
        out[t] = robust_log_density(dens, broad, outlier)
    return out


def loo_compare(ll_a: np.ndarray, ll_b: np.ndarray, names=("baseline", "fitted")) -> dict:
    """PSIS-LOO of two models of the same observations, with arviz.

    Parameters
    ----------
    ll_a, ll_b : ndarray (draws, n_obs)
        Pointwise log-likelihoods.

    Returns
    -------
    dict
        elpd_<name> and se_<name>, elpd_diff (second minus first; positive = the second predicts the
        observations better), dse (standard error of the difference), pareto_k_max per model.
    """
    import arviz as az

    models, out = {}, {}
    for name, ll in zip(names, (ll_a, ll_b)):
        ll = np.asarray(ll, float)
        idata = az.from_dict(posterior={"mu": np.zeros((1, ll.shape[0]))},
                             log_likelihood={"y": ll[None]})
        models[name] = idata
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loo = az.loo(idata, pointwise=True)
        out[f"elpd_{name}"] = round(float(loo.elpd_loo), 3)
        out[f"se_{name}"] = round(float(loo.se), 3)
        out[f"pareto_k_max_{name}"] = round(float(np.nanmax(np.asarray(loo.pareto_k))), 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        table = az.compare(models, ic="loo")
    first = table.index[0]
    diff = float(table.loc[names[1] if first == names[0] else names[0], "elpd_diff"])
    dse = float(table.loc[names[1] if first == names[0] else names[0], "dse"])
    # arviz reports the difference to the best model (>= 0); sign it as "second minus first"
    out["elpd_diff"] = round(diff if first == names[1] else -diff, 3)
    out["dse"] = round(dse, 3)
    return out


def energy_distances(obs: dict, sim: dict) -> dict:
    """Energy distance per component ``{name: distance}`` between observed and simulated marginals.

    Each component is divided by the observed standard deviation first, so the distances of
    components in different units are comparable [-].
    """
    out = {}
    for name, a in obs.items():
        a = np.asarray(a, float)
        b = np.asarray(sim.get(name, []), float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if len(a) < 2 or len(b) < 2:
            continue
        sd = a.std(ddof=1) or 1.0
        out[name] = round(float(stats.energy_distance(a / sd, b / sd)), 5)
    return out
