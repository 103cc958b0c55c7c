"""Name: signatures of the catalogued mechanisms and their match to the observed mismatch.

A *candidate* is one mechanism at one location (a zone, a band along the
slope, or everywhere). Its *signature* is the vector, over the same
components as the predictive check, of the standardized shift of the means
that the mechanism produces when it is switched on, obtained by simulating
it at a reference magnitude::

    s_k(theta) = (mean_k[mechanism at theta] - mean_k[baseline]) / sd_k[baseline]

The observed mismatch is ``d_k = (mean_k[obs] - mean_k[baseline]) / sd_k[baseline]``
with standard error ``e_k``. Each candidate is fitted with one non-negative
scale ``beta`` (``d ~ beta s``) at each simulated magnitude by minimising
``-2 log`` of the Gaussian likelihood of the residual (observation error,
signature noise and, for a random-field ensemble, the low-rank covariance of
its realisations; :func:`fit_signature`); the candidates are ranked by that
``chi2_res`` (equivalently by ``AIC = chi2_res + 2``, against ``chi2_0 =
sum (d_k / e_k)^2`` for the baseline). See docs/diagnose.md ("Name").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from .locate import MIN_COUNT, Component, Realisations, lowrank_deviance

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Candidate:
    """One mechanism at one location.

    Attributes
    ----------
    mechanism : str
        Catalogue name (``"zone_dissipation"``, ``"porosity"``, ...).
    location : str
        Where it acts (``"zone 2"``, ``"band 40-80 m"``, ``"everywhere"``).
    parameter, units : str
        Name and units of the mechanism's parameter.
    baseline : float
        Parameter value meaning "absent".
    allowed : (float, float)
        Allowed range of the parameter.
    probes : tuple of float
        Magnitudes simulated for the signature.
    doc : str
        The physics and its expected signature, one sentence.
    spec : dict
        Level-specific description of the location (zone id, polygon...).
    """

    mechanism: str
    location: str
    parameter: str
    units: str
    baseline: float
    allowed: tuple
    probes: tuple
    doc: str = ""
    spec: dict = field(default_factory=dict, compare=False, hash=False)

    @property
    def label(self) -> str:
        return f"{self.mechanism} @ {self.location}"


def component_moments(values: dict, components: list[Component]) -> dict:
    """``{key: (mean, variance, n)}`` of every component with at least 2 finite values."""
    out = {}
    for c in components:
        a = np.asarray(values.get(c.key, []), float)
        a = a[np.isfinite(a)]
        if len(a) >= 2:
            out[c.key] = (float(a.mean()), float(a.var(ddof=1)), len(a))
    return out


def mismatch_vector(obs_m: dict, base_m: dict, components: list[Component]):
    """Standardized observed mismatch ``d`` [-], its standard error ``e`` [-] and the keys used."""
    keys, d, e = [], [], []
    for c in components:
        if c.key not in obs_m or c.key not in base_m or obs_m[c.key][2] < MIN_COUNT:
            continue
        mo, vo, no = obs_m[c.key]
        mb, vb, nb = base_m[c.key]
        sd = np.sqrt(vb) if vb > 0 else (np.sqrt(vo) if vo > 0 else 1.0)
        keys.append(c.key)
        d.append((mo - mb) / sd)
        e.append(np.sqrt(vo / no + vb / nb) / sd if (vo > 0 or vb > 0) else 1.0 / np.sqrt(no))
    return keys, np.array(d), np.maximum(np.array(e), 1e-6)


def signature_vector(sig_m: dict, base_m: dict, keys: list) -> tuple[np.ndarray, np.ndarray]:
    """Standardized shift ``s`` [-] of a simulated mechanism on ``keys`` and its Monte Carlo error."""
    s, w = [], []
    for k in keys:
        mb, vb, nb = base_m[k]
        sd = np.sqrt(vb) if vb > 0 else 1.0
        if k not in sig_m:
            # the mechanism removes this stratum entirely: a large shift in an unknown direction
            s.append(0.0)
            w.append(1.0)
            continue
        ms, vs, ns = sig_m[k]
        s.append((ms - mb) / sd)
        w.append(np.sqrt(vs / ns + vb / nb) / sd)
    return np.array(s), np.array(w)


def fit_signature(d: np.ndarray, e: np.ndarray, s: np.ndarray, w: np.ndarray, beta_max: float = 3.0,
                  U: np.ndarray | None = None) -> dict:
    """Scale of one signature: ``d ~ beta s`` with ``0 <= beta <= beta_max``.

    The residual ``d - beta s`` has covariance ``diag(e_k^2 + beta^2 w_k^2) + beta^2 U U^T``: observation
    error, Monte Carlo noise of the signature and, for a random-field ensemble, the realisation
    effect, one draw shared by all components whose covariance ``U U^T`` (U: the realisations'
    standardized deviations, scaled by ``sqrt((1 + 1/R) / (R - 1))``; the shifts grow with the
    magnitude like the signature) has the rank of the realisations. The criterion is ``-2 log`` of
    that Gaussian likelihood relative to the observation error alone::

        chi2_res = quad(beta) + log det M + sum_k log((e_k^2 + beta^2 w_k^2) / e_k^2)

    (:func:`rockpipe.diagnose.locate.lowrank_deviance`), so widening the predictive costs its
    log-determinant, and the realisations can absorb a mismatch only along the patterns they make.
    ``beta`` minimises it on a grid of 121 values refined by a golden-section search.

    Returns
    -------
    dict
        beta [-], chi2_res [-], chi2_0 [-], share_explained [-] (``1 - chi2_res / chi2_0``),
        penalty [-] (the log-determinant part of chi2_res).
    """
    chi2_0 = float(np.sum((d / e) ** 2))

    def crit(beta):
        var = e ** 2 + beta ** 2 * w ** 2
        pen = float(np.sum(np.log(var / e ** 2)))
        if U is None or beta == 0.0:
            return float(np.sum((d - beta * s) ** 2 / var)) + pen, pen
        quad, logdet = lowrank_deviance(d - beta * s, var, beta * U)
        return quad + pen + logdet, pen + logdet

    betas = np.linspace(0.0, beta_max, 121)
    vals = [crit(b)[0] for b in betas]
    i = int(np.argmin(vals))
    lo, hi = betas[max(i - 1, 0)], betas[min(i + 1, len(betas) - 1)]
    g = (np.sqrt(5) - 1) / 2
    for _ in range(20):
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        if crit(a)[0] < crit(b)[0]:
            hi = b
        else:
            lo = a
    beta = 0.5 * (lo + hi)
    if crit(beta)[0] > vals[i]:
        beta = float(betas[i])
    chi2, pen = crit(beta)
    return {"beta": float(beta), "chi2_res": chi2, "chi2_0": chi2_0, "penalty": pen,
            "share_explained": float(1 - chi2 / chi2_0) if chi2_0 > 0 else 0.0}


def realisation_matrix(rz: Realisations | None, base_m: dict, keys: list) -> np.ndarray | None:
    """Scaled realisation deviations ``U`` (K, R) of a signature on ``keys``, in baseline sd units [-].

    Rows of components some realisation does not reach are 0 (no realisation effect assumed there).
    """
    if rz is None or rz.n < 2:
        return None
    R = rz.n
    U = np.zeros((len(keys), R))
    have = [i for i, k in enumerate(keys) if k in rz.means]
    if have:
        dev = rz.deviations([keys[i] for i in have])
        sd = np.array([np.sqrt(base_m[keys[i]][1]) or 1.0 for i in have])
        U[have] = dev / sd[:, None]
    return U * np.sqrt((1.0 + 1.0 / R) / (R - 1))


def rank_candidates(obs_m: dict, base_m: dict, signatures: dict, candidates: list[Candidate],
                    components: list[Component], realisation: dict | None = None) -> list[dict]:
    """Rank the candidates by how well their simulated signatures explain the observed mismatch.

    Parameters
    ----------
    obs_m, base_m : dict
        Component moments of the observations and of the baseline simulation.
    signatures : dict
        ``{(candidate label, probe value): component moments}`` of the mechanism simulations.
    candidates : list of Candidate
    components : list of Component
    realisation : dict, optional
        ``{(candidate label, probe value): Realisations}`` of the ensemble simulations
        (:func:`rockpipe.diagnose.locate.realisations`).

    Returns
    -------
    list of dict
        One entry per candidate, best (lowest AIC) first: mechanism, location, parameter, probe (the
        magnitude whose signature fits best), beta, chi2_res, chi2_0, share_explained, aic, delta_aic_baseline
        (``aic - chi2_0``; negative = better than the baseline).
    """
    keys, d, e = mismatch_vector(obs_m, base_m, components)
    ranked = []
    for cand in candidates:
        best = None
        for probe in cand.probes:
            sig = signatures.get((cand.label, probe))
            if sig is None:
                continue
            s, w = signature_vector(sig, base_m, keys)
            U = realisation_matrix((realisation or {}).get((cand.label, probe)), base_m, keys)
            fit = fit_signature(d, e, s, w, U=U)
            fit["probe"] = probe
            if best is None or fit["chi2_res"] < best["chi2_res"]:
                best = fit
        if best is None:
            continue
        aic = best["chi2_res"] + 2.0
        ranked.append({"mechanism": cand.mechanism, "location": cand.location, "parameter": cand.parameter,
                       "units": cand.units, **{k: round(v, 4) if isinstance(v, float) else v
                                                for k, v in best.items()},
                       "aic": round(aic, 3), "delta_aic_baseline": round(aic - best["chi2_0"], 3)})
    ranked.sort(key=lambda r: r["aic"])
    for i, r in enumerate(ranked):
        r["rank"] = i + 1
    return ranked
