"""Scores of simulated distributions against observations (small pure functions).

Conventions: ``sim`` are samples of the prediction, ``obs`` the recorded
values; lengths and positions in [m], velocities in [m/s].
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from rockpipe.checks import check_range
from rockpipe.errors import InputError
from rockpipe.trajectory import Raster


def _finite(a, name: str) -> np.ndarray:
    a = np.asarray(a, float)
    a = a[np.all(np.isfinite(a), axis=tuple(range(1, a.ndim)))] if a.ndim > 1 else a[np.isfinite(a)]
    if len(a) == 0:
        raise InputError(name, "no finite value", "at least one finite sample")
    return a


def ecdf(a) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF: sorted values and their probabilities ``(i + 1) / n`` [-]."""
    a = np.sort(_finite(a, "ecdf sample"))
    return a, np.arange(1, len(a) + 1) / len(a)


def energy_distance(sim, obs, max_pairs: int = 4_000_000) -> float:
    """Energy distance between two samples of points in R^d (Szekely and Rizzo 2013) [unit of the data].

    ``D = sqrt(2 E|X - Y| - E|X - X'| - E|Y - Y'|)``, the form
    :func:`scipy.stats.energy_distance` returns in 1D (and equal to it
    there). Large samples are reduced by an even stride (no random draw),
    so that at most ``max_pairs`` distances are formed per term.
    """
    x = _finite(sim, "energy distance sample")
    y = _finite(obs, "energy distance sample")
    x = x.reshape(len(x), -1)
    y = y.reshape(len(y), -1)

    def thin(a):
        k = int(np.ceil(len(a) / np.sqrt(max_pairs)))
        return a[::k] if k > 1 else a

    def mean_dist(a, b):
        return float(np.mean(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)))

    xs, ys = thin(x), thin(y)
    d = 2 * mean_dist(xs, ys) - mean_dist(xs, xs) - mean_dist(ys, ys)
    return float(np.sqrt(max(d, 0.0)))


def ks_statistic(sim, obs) -> float:
    """Two-sample Kolmogorov-Smirnov distance between the CDFs [-]."""
    return float(stats.ks_2samp(_finite(sim, "ks sample"), _finite(obs, "ks sample")).statistic)


def share_inside_frequency(pass_frequency: Raster, points, level: float) -> float:
    """Share of ``points`` (x, y) [m] on cells whose pass frequency is at least ``level`` [-].

    The simulated ``level`` pass-frequency limit (the 1 % or 5 % contour of
    a hazard map) encloses the cells that at least that share of the
    simulated boulders crossed; a point off the grid is outside.
    """
    check_range("pass-frequency level", level, 0.0, 1.0, low_open=True, high_open=True)
    p = np.atleast_2d(np.asarray(points, float))
    f = pass_frequency.sample(p[:, 0], p[:, 1], fill=0.0)
    return float(np.mean(np.nan_to_num(f) >= level))


def share_inside_quantiles(sim, obs, level: float) -> float:
    """Share of ``obs`` inside the central ``1 - 2 level`` interval of ``sim`` (e.g. 0.01 -> [q1, q99])."""
    check_range("quantile level", level, 0.0, 0.5, low_open=True, high_open=True)
    lo, hi = np.quantile(_finite(sim, "quantile sample"), [level, 1 - level])
    o = _finite(obs, "quantile observations")
    return float(np.mean((o >= lo) & (o <= hi)))


def interval_coverage(samples, obs, width: float) -> np.ndarray:
    """Whether each observation lies in the central ``width`` interval of its own predictive samples.

    Parameters
    ----------
    samples : array_like, shape (m, n, ...)
        ``m`` predictive draws for each of ``n`` observations.
    obs : array_like, shape (n, ...)
    width : float
        Central probability of the interval (0.5, 0.9) [-].

    Returns
    -------
    ndarray of bool, shape (n, ...)
    """
    check_range("interval width", width, 0.0, 1.0, low_open=True, high_open=True)
    s = np.asarray(samples, float)
    lo, hi = np.quantile(s, [(1 - width) / 2, (1 + width) / 2], axis=0)
    o = np.asarray(obs, float)
    return (o >= lo) & (o <= hi)


def pit(samples, obs) -> np.ndarray:
    """Probability integral transform: share of predictive draws below each observation [-], shape (n, ...)."""
    s = np.asarray(samples, float)
    return np.mean(s < np.asarray(obs, float)[None], axis=0)


def kde_log_score(samples, obs) -> np.ndarray:
    """Log predictive density [log(1 / unit^d)] of each observation under a Gaussian KDE of its draws.

    Parameters
    ----------
    samples : array_like, shape (m, n, d)
        ``m`` predictive draws (d-dimensional) for each of ``n`` observations.
    obs : array_like, shape (n, d)

    Returns
    -------
    ndarray (n,)
        ``log p(obs_i)`` (Scott's bandwidth; higher is better). Draws with a
        singular covariance (a deterministic component) are scored with a
        Gaussian of their mean and covariance + 1e-6 of the largest variance.
    """
    s = np.asarray(samples, float)
    o = np.asarray(obs, float)
    out = np.empty(len(o))
    for i in range(len(o)):
        x = s[:, i, :].T                                        # (d, m)
        cov = np.atleast_2d(np.cov(x))
        jitter = 1e-6 * max(float(np.max(np.diag(cov))), 1e-12)
        try:
            out[i] = float(stats.gaussian_kde(x).logpdf(o[i][:, None])[0])
        except np.linalg.LinAlgError:            # degenerate draws: a regularised Gaussian instead
            out[i] = float(stats.multivariate_normal(x.mean(1), cov + jitter * np.eye(len(cov))).logpdf(o[i]))
    return out


def energy_score(samples, obs, max_draws: int = 1000) -> np.ndarray:
    """Energy score ``E|X - y| - 0.5 E|X - X'|`` of each observation [unit of the data] (lower is better).

    The multivariate CRPS (Gneiting and Raftery 2007): proper like the log
    score, but it grows only linearly with the miss distance, so a single
    far-off proxy event does not swamp the mean. ``samples`` (m, n, d),
    ``obs`` (n, d); ``E|X - X'|`` uses an even stride of at most ``max_draws`` draws.
    """
    s = np.asarray(samples, float)
    o = np.asarray(obs, float)
    k = int(np.ceil(s.shape[0] / max_draws))
    out = np.empty(len(o))
    for i in range(len(o)):
        x = s[:, i, :]
        xs = x[::k]
        t1 = np.linalg.norm(x - o[i], axis=1).mean()
        t2 = np.linalg.norm(xs[:, None, :] - xs[None, :, :], axis=-1).mean()
        out[i] = t1 - 0.5 * t2
    return out
