"""Locate: stratified posterior predictive checks with multiplicity control.

Each *component* is one (quantity, stratum) pair, e.g. ``("vn_out",
"alpha_in in [20, 40) deg")`` or ``("pass_beyond", "s > 120 m")``, holding a
1-D sample of values (a 0/1 indicator for counts and fractions). The
observed sample of a component is compared with the simulated predictive
sample of the same component:

* effect size: standardized mean difference ``d = (mean_obs - mean_sim) / sd_sim``;
* evidence: a z-test of the means under the null (:func:`null_z`, the simulated
  variance for both means) and, for continuous quantities, the two-sample
  Kolmogorov-Smirnov test, combined by Bonferroni (``p = min(1, 2 min(p_z, p_KS))``);
* multiplicity: Benjamini-Hochberg over every component of a diagnosis
  (:func:`benjamini_hochberg`); a located mismatch also needs ``|d|`` or the KS
  distance >= :data:`MIN_EFFECT`;
* ensembles over random fields: :class:`Realisations`, the low-rank deviance
  :func:`lowrank_deviance` and the Monte Carlo :func:`realisation_check`.

See docs/diagnose.md ("Locate").
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from rockpipe.errors import InputError

log = logging.getLogger(__name__)

#: False-discovery rate of the located mismatches.
FDR = 0.01
#: Fewest values on each side for a component to be tested.
MIN_COUNT = 8
#: Smallest effect a located mismatch must have: the absolute standardized mean difference or the KS distance [-].
#: Below it a "significant" difference is not practically relevant (and, with heavy-tailed quantities,
#: it is where the tests are least reliable).
MIN_EFFECT = 0.1


#: Units of each checked quantity and of its means (``units`` of a report's mismatch entries): the
#: recorded and derived impact outputs, the trajectory level's positions, heights, energies and shares
#: of boulders, and ``"signature"``, a directional test (a projection of the standardized checks on a
#: candidate's signature, without a unit).
QUANTITY_UNITS = {
    "vt_out": "m/s", "vn_out": "m/s", "omega_out": "rad/s", "e_n": "-", "slip": "m/s", "signature": "-",
    "runout": "m", "lateral": "m", "lateral_spread": "m", "runout_dispersion": "m", "lateral_dispersion": "m",
    "pass_beyond": "share", "stops_in_zone": "share", "crossed": "share",
    "H_max": "m", "H_dispersion": "m", "Ec_max": "kJ", "speed": "m/s",
    "crossing_lateral": "m", "crossing_dispersion": "m",
}


@dataclass(frozen=True)
class Component:
    """One (quantity, stratum) of a level; ``binary`` for 0/1 indicators (counts, fractions).

    ``shape_test`` False: only the mean is tested (no KS), for values that are not i.i.d. draws of
    one distribution, e.g. deviations from the sample's own median, whose distribution depends on
    the sample size through the median's error (KS then flags a 300-value sample against a
    3000-value one even when both come from the same model).

    ``resolution``: the recording resolution of the quantity [its units], the standard deviation of
    a Gaussian recording error. The stratified check compares the two samples as they would be
    recorded (:func:`at_resolution`), so differences far below it are not located.
    """

    quantity: str
    where: str
    binary: bool = False
    #: Numeric position of the stratum along its covariate (for residual plots), e.g. distance [m].
    position: float = float("nan")
    shape_test: bool = True
    resolution: float = 0.0

    @property
    def key(self) -> tuple[str, str]:
        return (self.quantity, self.where)



def read_observed_table(source) -> pd.DataFrame:
    """Recordings from a CSV path (``#`` comments allowed) or a copy of a table-like object."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise InputError("observed", str(path), "an existing CSV file")
        df = pd.read_csv(path, comment="#")
    else:
        df = pd.DataFrame(source).copy()
    return df


def welch_z(a: np.ndarray, b: np.ndarray, extra_var: float = 0.0) -> tuple[float, float]:
    """Welch z statistic of ``mean(a) - mean(b)`` and its standard error.

    Parameters
    ----------
    a, b : ndarray
        Samples [unit of the quantity].
    extra_var : float
        Further variance of ``mean(b)`` as a predictor of ``mean(a)`` [unit^2], e.g. the
        between-realisation variance of a random-field ensemble (:func:`realisation_variance`).

    Returns
    -------
    (z [-], se [unit])
    """
    va = a.var(ddof=1) / len(a) if len(a) > 1 else 0.0
    vb = b.var(ddof=1) / len(b) if len(b) > 1 else 0.0
    se = float(np.sqrt(va + vb + max(float(extra_var), 0.0)))
    diff = float(a.mean() - b.mean())
    if se == 0.0:
        return (0.0 if diff == 0.0 else np.sign(diff) * np.inf), 0.0
    return diff / se, se


def standardized_mean_difference(obs: np.ndarray, sim: np.ndarray, binary: bool = False) -> float:
    """``(mean_obs - mean_sim) / sd_sim`` [-] (for a 0/1 indicator the Bernoulli sd of the simulation).

    A zero simulated spread uses the pooled spread, then 1 (so a difference is never divided by 0).
    """
    if binary:
        p = float(np.clip(sim.mean(), 0.5 / len(sim), 1 - 0.5 / len(sim)))
        sd = np.sqrt(p * (1 - p))
    else:
        sd = float(sim.std(ddof=1)) if len(sim) > 1 else 0.0
        if sd == 0.0:
            sd = float(np.concatenate([obs, sim]).std(ddof=1)) or 1.0
    return float((obs.mean() - sim.mean()) / sd)


def null_z(obs: np.ndarray, sim: np.ndarray, extra_var: float = 0.0) -> float:
    """z statistic of ``mean(obs) - mean(sim)`` under the null "the recordings are draws of the model" [-].

    Under that null both means share the simulated distribution's variance, which the large simulated
    sample estimates far better than the recordings do: with a heavy-tailed quantity (passing heights,
    where a few boulders fly high) a sample of a few hundred recordings usually misses the tail, so
    its own variance is too small and a Welch z would be anti-conservative (it raised 5 of 40 null
    checks of H_max above p = 0.01 on the synthetic slope). ``extra_var`` as in :func:`welch_z`.
    """
    vs = sim.var(ddof=1) if len(sim) > 1 else 0.0
    if vs == 0.0:
        vs = np.concatenate([obs, sim]).var(ddof=1) if len(obs) + len(sim) > 1 else 0.0
    se = float(np.sqrt(vs * (1.0 / len(obs) + 1.0 / len(sim)) + max(float(extra_var), 0.0)))
    diff = float(obs.mean() - sim.mean())
    if se == 0.0:
        return 0.0 if diff == 0.0 else float(np.sign(diff) * np.inf)
    return diff / se


def component_pvalue(obs: np.ndarray, sim: np.ndarray, binary: bool, extra_var: float = 0.0) -> float:
    """Two-sided p-value of "same distribution": z of the means (:func:`null_z`), with KS when continuous.

    With a between-realisation variance (``extra_var`` > 0, an ensemble over random fields) only the
    z-test is used: the recordings come from one realisation, so they are not an i.i.d. sample of
    the ensemble's mixture distribution, which is what KS would test.
    """
    z = null_z(obs, sim, extra_var)
    if binary or extra_var > 0:
        # Fisher's exact test for small counts would be nicer; the z-test is fine with MIN_COUNT per side.
        return float(2 * stats.norm.sf(abs(z))) if np.isfinite(z) else 0.0
    p_z = float(2 * stats.norm.sf(abs(z))) if np.isfinite(z) else 0.0
    p_ks = float(stats.ks_2samp(obs, sim).pvalue)
    return min(1.0, 2 * min(p_z, p_ks))


def benjamini_hochberg(p: np.ndarray) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (q-values) [-], same order as ``p``."""
    p = np.asarray(p, float)
    n = len(p)
    if n == 0:
        return p
    order = np.argsort(p)
    ranked = p[order] * n / np.arange(1, n + 1)
    q = np.minimum.accumulate(ranked[::-1])[::-1]
    out = np.empty(n)
    out[order] = np.minimum(q, 1.0)
    return out


def realisation_variance(part_features: list[dict], components: list[Component]) -> dict:
    """Between-realisation variance of each component's mean [unit^2] of an ensemble simulation.

    A candidate whose mechanism is a random field (terrain roughness) is simulated as an ensemble
    over R realisations, while the recordings come from one unknown realisation. The recordings'
    mean then differs from the ensemble mean by the realisation-to-realisation scatter of the mean
    (variance ``v``) plus the error of the ensemble mean (``v / R``), which the Welch z must include.
    ``v`` is the method-of-moments (random-effects) estimate: the sample variance of the R part means
    minus their mean Monte Carlo variance ``var_j / n_j`` (floored at 0), so the sampling error of
    each part, already in the z's variance, is not counted twice.

    Parameters
    ----------
    part_features : list of dict
        ``{component key: ndarray}`` of each realisation's simulated values (R >= 2 of them).
    components : list of Component

    Returns
    -------
    dict
        ``{component key: v (1 + 1/R)}`` for the components with at least 2 values in at least 2 parts.
    """
    out = {}
    for c in components:
        means, mc = [], []
        for f in part_features:
            a = np.asarray(f.get(c.key, []), float)
            a = a[np.isfinite(a)]
            if len(a) >= 2:
                means.append(float(a.mean()))
                mc.append(float(a.var(ddof=1)) / len(a))
        if len(means) >= 2:
            v = max(float(np.var(means, ddof=1)) - float(np.mean(mc)), 0.0)
            out[c.key] = v * (1.0 + 1.0 / len(means))
    return out


@dataclass
class Realisations:
    """Per-realisation component means of an ensemble over random fields (terrain roughness).

    Attributes
    ----------
    means : dict
        ``{component key: ndarray (R,)}`` mean of each realisation's values [unit of the component],
        for the components with at least 2 values in every realisation.
    var : dict
        ``{component key: v (1 + 1/R)}`` (:func:`realisation_variance`), the diagonal used by the
        per-component checks.
    mc : dict
        ``{component key: mean Monte Carlo variance of a realisation's mean}`` [unit^2].
    """

    means: dict
    var: dict
    mc: dict = None

    @property
    def n(self) -> int:
        return len(next(iter(self.means.values()))) if self.means else 0

    def deviations(self, keys) -> np.ndarray:
        """(K, R) realisation deviations of the component means, rows in ``keys`` order.

        The deviations of the realisation means from their average, each row scaled by
        ``sqrt(f_k)``, ``f_k = max(0, 1 - mc_k / var_k)`` the share of their scatter that is not the
        Monte Carlo error of the part means (:func:`realisation_shares`): at a small amplitude the
        parts differ mostly by sampling noise, whose span would otherwise let the ensemble absorb
        any pattern (it named forests and a zone dissipation "roughness" in the seed-4099 run).
        """
        d = np.array([self.means[k] for k in keys], float).reshape(len(keys), self.n)
        d = d - d.mean(1, keepdims=True)
        if self.mc:
            d = d * realisation_shares(d, np.array([self.mc.get(k, 0.0) for k in keys]))[:, None]
        return d


def realisation_shares(dev: np.ndarray, mc: np.ndarray) -> np.ndarray:
    """``sqrt(max(0, 1 - mc_k / var_k))`` [-] per row of realisation deviations ``dev`` (K, R).

    ``var_k`` is the sample variance of row k, ``mc_k`` the Monte Carlo variance of one part mean:
    the method-of-moments share of the scatter due to the realisations (as in
    :func:`realisation_variance`), as a scale of the standard deviation.
    """
    v = dev.var(1, ddof=1) if dev.shape[1] > 1 else np.zeros(len(dev))
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(v > 0, 1.0 - np.asarray(mc, float) / v, 0.0)
    return np.sqrt(np.clip(f, 0.0, 1.0))


#: Share of an ensemble's realisations that must reach a stratum (>= 2 values) for it to be part of
#: the low-rank realisation model (:func:`realisations`).
MIN_PRESENT_SHARE = 0.5


def realisations(part_features: list[dict], components: list[Component]) -> Realisations:
    """:class:`Realisations` of an ensemble from its parts' features."""
    means, mc = {}, {}
    R = len(part_features)
    for c in components:
        m, v = np.full(R, np.nan), []
        for j, f in enumerate(part_features):
            a = np.asarray(f.get(c.key, []), float)
            a = a[np.isfinite(a)]
            if len(a) >= 2:
                m[j] = float(a.mean())
                v.append(float(a.var(ddof=1)) / len(a))
        present = np.isfinite(m)
        # a stratum that a few rough fields never reach (no boulder crossing a far line on one of
        # them) stays in the low-rank model: those realisations' means are set to the others'
        # average, i.e. no deviation of their own. Dropping the component instead left it with a
        # near-zero diagonal variance, and an amplitude whose rougher fields stop one realisation's
        # boulders short of a line was charged hundreds (docs/diagnose.md, "Locate").
        if present.sum() >= max(2, MIN_PRESENT_SHARE * R):
            m[~present] = m[present].mean()
            means[c.key] = m
            mc[c.key] = float(np.mean(v))
    return Realisations(means, realisation_variance(part_features, components), mc)


def lowrank_deviance(r: np.ndarray, var: np.ndarray, V: np.ndarray) -> tuple[float, float]:
    """``-2 log`` Gaussian density of residuals ``r`` with covariance ``diag(var) + V V^T`` (up to constants).

    The realisation effect of a random field is one draw shared by every component, so its
    covariance across components is ``V V^T`` of low rank (V: the realisations' deviations, scaled):
    it can absorb a mismatch only along the patterns the realisations actually make, not any
    pattern component by component (a diagonal variance would let a large realisation scatter in
    lateral position "explain" a side slope). Woodbury identity, ``M = I + V^T diag(var)^-1 V``.

    Returns
    -------
    (quadratic form [-], log det M [-]) -- the full criterion is their sum plus ``sum log var``.
    """
    r = np.asarray(r, float)
    var = np.asarray(var, float)
    V = np.asarray(V, float).reshape(len(r), -1)
    Vw = V / var[:, None]
    M = np.eye(V.shape[1]) + V.T @ Vw
    b = Vw.T @ r
    quad = float(r @ (r / var) - b @ np.linalg.solve(M, b))
    return max(quad, 0.0), float(np.linalg.slogdet(M)[1])


def conditional_z(obs: dict, sim: dict, components: list[Component], rz: "Realisations") -> dict:
    """z of each component given all the others under the low-rank realisation model [-].

    With ``C = diag(se^2) + V V^T`` (:func:`lowrank_deviance`) and residuals ``r`` of the means,
    ``z_k = (C^-1 r)_k / sqrt((C^-1)_kk)`` is the standardized residual of component k against its
    prediction from the other components (N(0, 1) under the model). A diagonal realisation variance
    per component tolerates any shift the realisations make in *some* realisation; this asks whether
    the shift of component k is the one the realisation implied by the *other* components makes.

    Returns
    -------
    dict
        ``{component key: z}`` for the components of ``rz.means`` that are tested.
    """
    keys, r, var = [], [], []
    for c in components:
        if c.key not in rz.means:
            continue
        a = np.asarray(obs.get(c.key, []), float)
        b = np.asarray(sim.get(c.key, []), float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if len(a) < MIN_COUNT or len(b) < 2:
            continue
        _, se = welch_z(a, b)
        if se <= 0:
            continue
        keys.append(c.key)
        r.append(float(a.mean() - b.mean()))
        var.append(se * se)
    if len(keys) < 2 or rz.n < 2:
        return {}
    R = rz.n
    V = rz.deviations(keys) * np.sqrt((1.0 + 1.0 / R) / (R - 1))
    Ci = np.linalg.inv(np.diag(var) + V @ V.T)
    z = (Ci @ np.array(r)) / np.sqrt(np.diag(Ci))
    return dict(zip(keys, z.tolist()))


def realisation_check(obs: dict, parts: list[dict], keys=None) -> dict:
    """Do the recordings look like one more realisation of an ensemble? A Monte Carlo test.

    The statistic is the low-rank deviance (:func:`lowrank_deviance`, quadratic part) of a sample
    against the other realisations: each realisation j against the R - 1 others (the reference, with
    its own sampling error), and the recordings against all R. ``p = (1 + #{q_j >= q_obs}) / (R + 1)``.

    Parameters
    ----------
    obs : dict
        Features of the recordings.
    parts : list of dict
        Features of each realisation (R >= 3).
    keys : list, optional
        Component keys (default: those with >= 2 values in the recordings and in every part).

    Returns
    -------
    dict
        q_obs, q_parts (list), p.
    """
    keys = [k for k in (obs if keys is None else keys) if len(np.asarray(obs.get(k, []))) >= MIN_COUNT
            and all(len(np.asarray(f.get(k, []))) >= 2 for f in parts)]
    keys = [k for k in keys if np.var(np.concatenate([np.asarray(f[k], float) for f in parts])) > 0]
    n_obs = {k: len(np.asarray(obs[k])) for k in keys}

    def stat(sample, sample_n, refs):
        pooled = {k: np.concatenate([np.asarray(f[k], float) for f in refs]) for k in keys}
        mu = np.array([pooled[k].mean() for k in keys])
        # the variance of one value: the references', or (a stratum they never reach, e.g. an indicator
        # that is 0 in all of them) the references' and the sample's together
        v1 = np.array([pooled[k].var(ddof=1) or np.concatenate([pooled[k], np.asarray(sample[k], float)]).var(ddof=1)
                       for k in keys])
        var = v1 * np.array([1.0 / sample_n[k] + 1.0 / len(pooled[k]) for k in keys])
        sample_means = np.array([np.mean(sample[k]) for k in keys])
        dev = np.array([[np.mean(f[k]) for f in refs] for k in keys])
        dev = dev - dev.mean(1, keepdims=True)
        mc = np.array([np.mean([np.var(np.asarray(f[k], float), ddof=1) / len(f[k]) for f in refs]) for k in keys])
        dev = dev * realisation_shares(dev, mc)[:, None]
        R = len(refs)
        V = dev * np.sqrt((1.0 + 1.0 / R) / (R - 1))
        return lowrank_deviance(sample_means - mu, np.maximum(var, 1e-300), V)[0]

    q_obs = stat(obs, n_obs, parts)
    q_parts = []
    for j in range(len(parts)):
        others = parts[:j] + parts[j + 1:]
        q_parts.append(stat(parts[j], {k: len(np.asarray(parts[j][k])) for k in keys}, others))
    p = (1 + sum(q >= q_obs for q in q_parts)) / (len(parts) + 1)
    return {"q_obs": round(q_obs, 3), "q_parts": [round(q, 3) for q in q_parts], "p": float(p),
            "n_components": len(keys)}


def at_resolution(values: np.ndarray, resolution: float, key, side: int) -> np.ndarray:
    """``values`` with a Gaussian recording error of sd ``resolution`` added [units of the values].

    The error is drawn from a seed fixed by the component ``key`` and the ``side`` (0 recordings,
    1 simulation), so a check gives the same answer every time it is made. Why: a point release on
    a smooth slope stops its boulders within centimetres of each other, and the KS test then flagged
    a right dissipative zone for stops 1-2 cm off the simulated ones (seed 8419 case 17: 13 checks
    left after the fit, KS 0.3-0.8, while the deviance was 42 and the goodness-of-fit p 0.275),
    which no field survey resolves.

    >>> import numpy as np
    >>> a = at_resolution(np.full(1000, 138.17), 0.5, ("runout", "release 3"), 0)
    >>> round(float(a.std()), 1), bool(np.array_equal(a, at_resolution(np.full(1000, 138.17), 0.5,
    ...                                                           ("runout", "release 3"), 0)))
    (0.5, True)
    """
    values = np.asarray(values, float)
    if resolution <= 0:
        return values
    rng = np.random.default_rng([zlib.crc32(repr(tuple(key)).encode()), int(side)])
    return values + rng.normal(0.0, float(resolution), len(values))


def compare_components(obs: dict, sim: dict, components: list[Component], fdr: float = FDR,
                       realisation_var: dict | None = None, min_effect: float = MIN_EFFECT) -> pd.DataFrame:
    """Stratified predictive check of every component.

    Parameters
    ----------
    obs, sim : dict
        ``{component key: ndarray}`` of observed and simulated values.
    components : list of Component
        Components to test (those with fewer than :data:`MIN_COUNT` values on a side are skipped).
    fdr : float
        Benjamini-Hochberg false-discovery rate.
    realisation_var : dict, optional
        ``{component key: variance [unit^2]}`` added to the variance of the simulated mean (an
        ensemble over random-field realisations, :func:`realisation_variance`), or a
        :class:`Realisations`: then the components it holds are tested by :func:`conditional_z`.
        A component with a ``resolution`` is tested at it (:func:`at_resolution`: z, KS and effect
        size on both samples with a recording error added; the reported means are the raw ones).
    min_effect : float
        A component is significant when ``q <= fdr`` and its absolute effect size or KS distance is at
        least this [-] (:data:`MIN_EFFECT`).

    Returns
    -------
    pandas.DataFrame
        One row per tested component: quantity, where, binary, position, n_obs, n_sim,
        mean_obs, mean_sim, effect_size (standardized mean difference), ks (KS distance, 0 for
        indicators), z (:func:`null_z`), p, q, significant.
    """
    cond = conditional_z(obs, sim, components, realisation_var) if isinstance(realisation_var, Realisations) else {}
    diagonal = _diagonal(realisation_var)
    rows = []
    for c in components:
        a = np.asarray(obs.get(c.key, []), float)
        b = np.asarray(sim.get(c.key, []), float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if len(a) < MIN_COUNT or len(b) < 2:   # an observed stratum the model hardly reaches is still tested
            continue
        mean_a, mean_b = float(a.mean()), float(b.mean())
        if c.resolution > 0 and not c.binary:
            a, b = at_resolution(a, c.resolution, c.key, 0), at_resolution(b, c.resolution, c.key, 1)
        ev = diagonal.get(c.key, 0.0)
        z = null_z(a, b, ev)
        mean_only = c.binary or not c.shape_test
        ks = 0.0 if mean_only else float(stats.ks_2samp(a, b).statistic)
        p = component_pvalue(a, b, mean_only, ev)
        if c.key in cond:                       # an ensemble: the component given the others (low-rank)
            z, ks = cond[c.key], 0.0
            p = float(2 * stats.norm.sf(abs(z)))
        rows.append({"quantity": c.quantity, "where": c.where, "binary": c.binary, "position": c.position,
                     "n_obs": len(a), "n_sim": len(b), "mean_obs": mean_a, "mean_sim": mean_b,
                     "effect_size": standardized_mean_difference(a, b, c.binary), "ks": ks, "z": float(z),
                     "p": p})
    table = pd.DataFrame(rows, columns=["quantity", "where", "binary", "position", "n_obs", "n_sim", "mean_obs",
                                        "mean_sim", "effect_size", "ks", "z", "p"])
    table["q"] = benjamini_hochberg(table["p"].to_numpy())
    big = np.maximum(table["effect_size"].abs().to_numpy(float), table["ks"].to_numpy(float)) >= min_effect
    table["significant"] = (table["q"] <= fdr) & big
    return table


def mismatch_list(table: pd.DataFrame) -> list[dict]:
    """The located mismatches (significant components), strongest first, as report entries."""
    sig = table[table["significant"]].sort_values("q")
    return [{"quantity": r.quantity, "where": r.where, "units": QUANTITY_UNITS.get(r.quantity, ""),
             "effect_size": round(float(r.effect_size), 4),
             "evidence": {"p": float(r.p), "q": float(r.q), "z": round(float(r.z), 3)},
             "mean_observed": float(r.mean_obs), "mean_simulated": float(r.mean_sim),
             "n_observed": int(r.n_obs), "n_simulated": int(r.n_sim)} for r in sig.itertuples()]


def _diagonal(realisation_var) -> dict:
    """``{component key: variance}`` of a plain dict or of a :class:`Realisations` (its ``var``)."""
    if isinstance(realisation_var, Realisations):
        return realisation_var.var or {}
    return realisation_var or {}


def omnibus_test(z: np.ndarray, correlation: np.ndarray) -> dict:
    """Do the components disagree together, whether or not one does alone? [-]

    The statistic is ``T = sum_k z_k^2``. Under the model the z are normal with the given correlation
    ``R``, so ``T`` is distributed as ``sum_i lambda_i chi2_1`` (``lambda_i`` the eigenvalues of ``R``),
    which Satterthwaite's scaled chi-square ``c chi2_nu`` matches in mean and variance:
    ``c = sum lambda^2 / sum lambda`` and ``nu = (sum lambda)^2 / sum lambda^2`` (the effective number
    of independent components). Strata that nest (the whole set and its angle bins) and quantities that
    move together (vn_out and e_n) make ``nu`` far smaller than the number of components, which is why
    the plain chi-square of ``len(z)`` degrees of freedom would not do.

    A small shift of every component, each within its own tolerance, is what the per-component tests
    with their false-discovery control miss and this test sees.

    Parameters
    ----------
    z : ndarray (p,)
        Standardized mean differences of the components [-].
    correlation : ndarray (p, p)
        Their correlation under the model [-].

    Returns
    -------
    dict
        ``statistic`` (T), ``df`` (nu), ``scale`` (c), ``p`` and ``n_components``.

    Examples
    --------
    >>> import numpy as np
    >>> r = omnibus_test(np.full(4, 1.5), np.eye(4))
    >>> round(r["statistic"], 2), r["df"], round(r["p"], 3)
    (9.0, 4.0, 0.061)
    """
    z = np.asarray(z, float)
    corr = np.asarray(correlation, float)
    if z.ndim != 1 or corr.shape != (len(z), len(z)):
        raise InputError("correlation", corr.shape, f"a ({len(z)}, {len(z)}) matrix for {len(z)} components")
    keep = np.isfinite(z)
    z, corr = z[keep], corr[np.ix_(keep, keep)]
    if len(z) == 0:
        return {"statistic": 0.0, "df": 0.0, "scale": 1.0, "p": 1.0, "n_components": 0}
    lam = np.clip(np.linalg.eigvalsh(0.5 * (corr + corr.T)), 0.0, None)
    scale = float((lam ** 2).sum() / lam.sum())
    df = float(lam.sum() ** 2 / (lam ** 2).sum())
    statistic = float((z ** 2).sum())
    return {"statistic": statistic, "df": df, "scale": scale, "p": float(stats.chi2.sf(statistic / scale, df)),
            "n_components": int(len(z))}


#: Power at which :func:`detection_limit` calls a change detectable [-].
DETECTION_POWER = 0.8


def detectable_z(n_components: int, fdr: float = FDR, power: float = DETECTION_POWER) -> float:
    """Expected z a lone disagreeing component needs to be found with probability ``power`` [-].

    Under Benjamini-Hochberg over ``n`` components, one component that disagrees alone is significant
    when its two-sided p is at most ``fdr / n``: ``|z| > z_c = Phi^-1(1 - fdr / (2 n))``. A test whose z
    has mean ``mu`` (and unit variance) passes with probability ``power`` when ``mu = z_c +
    Phi^-1(power)``. Several components that disagree together pass at a lower bar, so this is the
    cautious side.

    >>> round(detectable_z(40), 2)
    4.5
    """
    if not (isinstance(n_components, (int, np.integer)) and n_components >= 1):
        raise InputError("n_components", n_components, "an integer >= 1")
    if not 0.0 < power < 1.0:
        raise InputError("power", power, "a probability in (0, 1)")
    return float(stats.norm.isf(fdr / (2.0 * n_components)) + stats.norm.isf(1.0 - power))


def directional_expected_z(shift: np.ndarray, noise: np.ndarray, metric: np.ndarray, test_sd: float = 1.0) -> float:
    """Expected z of the directional test built from a simulated shift, were the recordings that shift [-].

    A probe's signature ``s_hat`` (probe minus reference, both simulated) is the true shift ``s`` plus
    noise of covariance ``noise`` (sampling; and the bed draw, when the mechanism regenerates the
    beds). The directional test weighs the component means by ``w = M^+ s_hat / sqrt(s_hat' M^+ s_hat)``
    (``M`` the ``metric``, so that ``w' M w = 1``) and divides by the test's standard deviation of ``w'``
    (mean difference), ``test_sd``. Its mean under recordings shifted by ``s`` is ``w' s / test_sd``, and
    ``w' s`` is estimated without the noise's bias, ``(s_hat' M^+ s_hat - tr(M^+ noise)) / sqrt(s_hat' M^+
    s_hat)`` (floored at 0): a probe that moves nothing gets 0, not the length of its noise.

    Parameters
    ----------
    shift : ndarray (p,)
        Simulated shift of the component means [unit].
    noise : ndarray (p,) or (p, p)
        Variance of each entry of ``shift``, or their covariance [unit^2].
    metric : ndarray (p, p)
        Covariance the weights are built with [unit^2].
    test_sd : float
        Standard deviation of the test's weighted mean difference [-] (1: the metric is the test's).

    Examples
    --------
    >>> import numpy as np
    >>> round(directional_expected_z(np.array([3.0, 4.0]), np.zeros(2), np.eye(2)), 6)
    5.0
    >>> directional_expected_z(np.array([1.0, -1.0]), np.ones(2), np.eye(2))
    0.0
    """
    s = np.nan_to_num(np.asarray(shift, float))
    noise = np.nan_to_num(np.asarray(noise, float))
    noise = np.diag(noise) if noise.ndim == 1 else noise
    m = np.asarray(metric, float)
    if s.ndim != 1 or m.shape != (len(s), len(s)) or noise.shape != m.shape:
        raise InputError("metric", m.shape, f"a ({len(s)}, {len(s)}) matrix, as noise, for a shift of length {len(s)}")
    if not test_sd > 0:
        raise InputError("test_sd", test_sd, "a standard deviation > 0")
    inv = np.linalg.pinv(m, rcond=1e-10, hermitian=True)
    q = float(s @ inv @ s)
    if q <= 0.0:
        return 0.0
    return float(max(q - float(np.trace(inv @ noise)), 0.0) / np.sqrt(q) / float(test_sd))


def detection_limit(values, expected_z, baseline: float, z_needed: float) -> float | None:
    """Parameter value at which a mechanism's expected z first reaches ``z_needed``, or None [param units].

    The expected z is 0 at the ``baseline`` (the mechanism absent) and ``expected_z[i]`` at
    ``values[i]`` (its probes, all on one side of the baseline); it is interpolated linearly in the
    parameter between them, in order of distance from the baseline, and the first crossing is the
    limit. None when no probe reaches it: the change is not detectable within the probed range.

    >>> detection_limit([0.5, 1.0], [2.0, 6.0], 0.0, 4.0)
    0.75
    >>> detection_limit([2.0], [1.0], 3.0, 4.0) is None
    True
    """
    v = np.asarray(values, float)
    ez = np.asarray(expected_z, float)
    if v.shape != ez.shape or v.ndim != 1:
        raise InputError("expected_z", ez.shape, f"one value per probe ({v.shape})")
    order = np.argsort(np.abs(v - baseline))
    prev_v, prev_z = float(baseline), 0.0
    for x, z in zip(v[order], ez[order]):
        if np.isfinite(z) and z >= z_needed:
            return float(prev_v + (z_needed - prev_z) / (z - prev_z) * (x - prev_v))
        if np.isfinite(z):
            prev_v, prev_z = float(x), max(float(z), prev_z)
    return None


def chi2_discrepancy(obs: dict, sim: dict, components: list[Component],
                     realisation_var: dict | None = None) -> float:
    """Sum over components of the squared Welch z of the means [-] (the synthetic-likelihood deviance).

    ``realisation_var`` as in :func:`compare_components`. A :class:`Realisations` gives the low-rank
    Gaussian deviance of :func:`lowrank_deviance` over the components it holds (quadratic form plus
    ``log det``: the realisation effect is one draw shared by all components). A plain dict of
    variances (diagonal, one independent realisation effect per component) adds to each component
    ``log(1 + v_k / se_k^2)`` (``se_k`` the Welch standard error without it): the deviance is then
    ``-2 log`` of the Gaussian synthetic likelihood up to a constant, log-determinant included, so a
    random-field ensemble cannot lower it just by widening its own predictive (a larger amplitude
    means a larger realisation variance, which would otherwise tolerate any mismatch).
    """
    total = 0.0
    lowrank = isinstance(realisation_var, Realisations) and realisation_var.n >= 2
    lr_keys, lr_r, lr_var = [], [], []
    for c in components:
        a = np.asarray(obs.get(c.key, []), float)
        b = np.asarray(sim.get(c.key, []), float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if len(a) < MIN_COUNT:
            continue
        if len(b) < 2:
            total += 25.0      # the model (almost) never reaches an observed stratum: a 5-sigma miss
            continue
        if lowrank:
            z, se = welch_z(a, b)
            if c.key in realisation_var.means and se > 0:
                lr_keys.append(c.key)
                lr_r.append(float(a.mean() - b.mean()))
                lr_var.append(se * se)
                continue
        # a component that some realisation never reaches (no boulder crosses a far line on one of
        # the fields) is outside the low-rank model: it keeps the diagonal realisation variance of the
        # realisations that reach it, as in compare_components (before, it got the plain Welch z: the
        # hidden amplitude on the hidden band of seed 5555 case 3 scored 2579, 2510 of it from the few
        # components outside the model)
        ev = max(float(_diagonal(realisation_var).get(c.key, 0.0)), 0.0)
        z, se = welch_z(a, b, ev)
        total += min(float(z) ** 2, 1e4) if np.isfinite(z) else 1e4
        if ev > 0:
            se0_sq = se * se - ev
            total += float(np.log(se * se / se0_sq)) if se0_sq > 0 else float(np.log1p(ev / 1e-12))
    if lr_keys:
        R = realisation_var.n
        V = realisation_var.deviations(lr_keys) * np.sqrt((1.0 + 1.0 / R) / (R - 1))
        quad, logdet = lowrank_deviance(np.array(lr_r), np.array(lr_var), V)
        total += min(quad, 1e4 * len(lr_keys)) + logdet
    return total


def component_z(obs: dict, sim: dict, components: list[Component]) -> np.ndarray:
    """Signed Welch z of ``mean(obs) - mean(sim)`` per component [-].

    NaN where the observed side has fewer than :data:`MIN_COUNT` values; ``+inf`` where the
    observations have them and the simulation has fewer than 2 (the model never reaches the stratum);
    ``+-inf`` where the means differ and neither side varies.
    """
    out = np.full(len(components), np.nan)
    for k, c in enumerate(components):
        a = np.asarray(obs.get(c.key, []), float)
        b = np.asarray(sim.get(c.key, []), float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if len(a) < MIN_COUNT:
            continue
        out[k] = welch_z(a, b)[0] if len(b) >= 2 else np.inf
    return out


def shrunk_covariance(X: np.ndarray) -> tuple[np.ndarray, float]:
    """Ledoit-Wolf covariance of the rows of ``X`` (n x p), shrunk towards ``mu I``.

    Ledoit & Wolf (2004), J. Multivariate Anal. 88, 365-411, eq. 14: the weight of the target is
    ``min(b^2, d^2) / d^2`` with ``d^2 = ||S - mu I||^2`` and ``b^2`` the sampling variability of
    ``S``. Returns the covariance and the shrinkage weight [-].

    >>> import numpy as np
    >>> C, w = shrunk_covariance(np.random.default_rng(0).normal(size=(40, 5)))
    >>> C.shape, bool(0.0 <= w <= 1.0)
    ((5, 5), True)
    """
    n, p = X.shape
    Xc = X - X.mean(0)
    S = Xc.T @ Xc / n
    mu = float(np.trace(S)) / p
    d2 = float(np.sum((S - mu * np.eye(p)) ** 2))
    b2 = float(sum(np.sum((np.outer(x, x) - S) ** 2) for x in Xc)) / n ** 2
    w = min(1.0, min(b2, d2) / d2) if d2 > 0 else 1.0
    return w * mu * np.eye(p) + (1.0 - w) * S, w


#: Fewest reference sets in which a component must be defined to enter the decorrelated statistic [-].
MIN_REFERENCE_SHARE = 0.8
#: Deviance a never-reached stratum adds to the decorrelated statistic (a 5-sigma miss), as in chi2_discrepancy.
UNREACHED = 25.0


def decorrelated_statistic(z_obs: np.ndarray, z_ref: np.ndarray) -> dict:
    """Mahalanobis distance of the recordings' component z from those of reference recording sets.

    The plain sum of squared z counts one direction as often as there are correlated components
    along it (the lateral spread of the stop points, their lateral dispersion and the dispersion
    of the crossing points at each line are one spread). Here the z of the recordings is compared
    with the ``n`` reference sets (rows of ``z_ref``, recordings simulated from the fitted model):
    each component is standardized by the reference sets' mean and standard deviation, and the
    distance uses their Ledoit-Wolf correlation (:func:`shrunk_covariance`), so correlated
    components count less (a component given twice adds 36-52 % of its own term again, not 100 %:
    the shrinkage towards independence keeps part of it), and the realisation effect of a random-field ensemble (each
    reference set on its own realisation) is in the covariance. Each reference set's own distance
    is computed leaving it out (its mean and covariance from the other ``n - 1``), as the
    recordings are not among the reference sets.

    Parameters
    ----------
    z_obs : ndarray (p,)
        Component z of the recordings (:func:`component_z`) [-].
    z_ref : ndarray (n, p)
        Component z of each reference set against the same simulated sample [-].

    Returns
    -------
    dict
        ``statistic`` (the recordings' distance [-]), ``reference`` (ndarray (n,), leave-one-out
        distances), ``p`` (``(1 + #{reference >= statistic}) / (n + 1)``), ``components`` (used),
        ``shrinkage`` [-].

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(1)
    >>> ref = rng.normal(size=(39, 4))
    >>> decorrelated_statistic(np.array([0.2, -0.5, 1.0, 0.3]), ref)["p"] > 0.05
    True
    >>> decorrelated_statistic(np.array([4.0, 4.0, 4.0, 4.0]), ref)["p"]
    0.025
    """
    z_obs = np.asarray(z_obs, float)
    z_ref = np.asarray(z_ref, float)
    n = len(z_ref)
    unreached = np.isinf(z_obs)          # the model never reaches the stratum, or never varies where it differs
    ref_unreached = np.isinf(z_ref)
    defined = np.isfinite(z_ref)
    use = np.isfinite(z_obs) & (defined.mean(0) >= MIN_REFERENCE_SHARE)
    X = np.where(defined, z_ref, np.nan)[:, use]
    X = np.where(np.isfinite(X), X, np.nanmean(X, 0))     # a set that misses a stratum: its mean
    varies = X.std(0) > 1e-12                              # a component constant in every set adds nothing
    use[np.flatnonzero(use)[~varies]] = False
    X = X[:, varies]
    x = z_obs[use]
    pen_obs = UNREACHED * int(unreached.sum())
    pen_ref = UNREACHED * ref_unreached[:, ~np.isnan(z_obs)].sum(1)

    def distance(v, R):
        if R.shape[1] == 0:
            return 0.0, 1.0
        m, sd = R.mean(0), R.std(0, ddof=1)
        sd = np.where(sd > 1e-12, sd, 1.0)
        C, w = shrunk_covariance((R - m) / sd)
        y = (v - m) / sd
        return float(y @ np.linalg.solve(C, y)), w

    stat, w = distance(x, X)
    stat += pen_obs
    ref = np.array([distance(X[j], np.delete(X, j, 0))[0] for j in range(n)]) + pen_ref if n > 2 \
        else np.full(n, np.inf)
    p = (1 + int(np.sum(ref >= stat))) / (n + 1)
    return {"statistic": float(stat), "reference": ref, "p": float(p), "components": int(use.sum()),
            "shrinkage": float(w)}


def common_shift_test(z_obs: np.ndarray, z_ref: np.ndarray, groups: dict) -> dict:
    """Do the recordings shift a family of parallel strata together, beyond what reference sets do?

    A random field moves each of several separate clouds (one per release point) its own way; a
    global effect outside the model (a sideways tilt of the terrain) moves them all alike. For each
    group of component indices the statistic is the t-ratio of its components' z,
    ``|mean(z)| / (sd(z) / sqrt(k))``: large when the clouds moved alike, whatever the size of the
    moves. It is scale-free on purpose: a field fitted at too small an amplitude makes every z larger
    but not more alike, so the test does not reject a right band fitted low (session 8's version
    standardized the mean z by the reference sets' and failed seed 6007 case 2 that way). The test
    statistic is the largest ratio over the groups; each reference set's own value is computed
    alike, and ``p = (1 + #{t_j >= t_obs}) / (n + 1)``.

    Parameters
    ----------
    z_obs : ndarray (p,)
        Component z of the recordings against the fitted sample (:func:`component_z`) [-].
    z_ref : ndarray (n, p)
        Component z of each reference recording set against the same sample [-].
    groups : dict
        ``{name: [component indices]}``: strata of one quantity in separate clouds.

    Returns
    -------
    dict
        ``statistic`` [-], ``p``, ``group`` (the name of the most shifted group), ``reference`` (ndarray).

    Examples
    --------
    >>> import numpy as np
    >>> ref = np.random.default_rng(2).normal(size=(79, 4))
    >>> common_shift_test(np.array([3.1, 2.9, 3.3, 2.8]), ref, {"lateral": [0, 1, 2, 3]})["p"]
    0.0125
    >>> common_shift_test(np.array([3.1, -2.9, 3.3, -2.8]), ref, {"lateral": [0, 1, 2, 3]})["p"] > 0.5
    True
    """
    z_obs = np.asarray(z_obs, float)
    z_ref = np.asarray(z_ref, float)
    n = len(z_ref)
    families = {}
    for name, idx in groups.items():
        idx = [i for i in idx if np.isfinite(z_obs[i]) and np.isfinite(z_ref[:, i]).mean() >= MIN_REFERENCE_SHARE]
        if len(idx) >= 2:
            families[name] = idx
    if not families or n < 3:
        return {"statistic": 0.0, "p": 1.0, "group": None, "reference": np.zeros(n)}

    def ratio(z) -> float:
        z = z[np.isfinite(z)]
        if len(z) < 2:
            return 0.0
        m, sd = abs(float(z.mean())), float(z.std(ddof=1))
        if sd <= 1e-12 * max(m, 1.0):
            return np.inf if m > 0 else 0.0
        return m / (sd / np.sqrt(len(z)))

    per_group = {name: ratio(z_obs[idx]) for name, idx in families.items()}
    group = max(per_group, key=per_group.get)
    stat = per_group[group]
    ref = np.array([max(ratio(row[idx]) for idx in families.values()) for row in z_ref])
    return {"statistic": float(stat), "p": (1 + int(np.sum(ref >= stat))) / (n + 1), "group": group,
            "reference": ref}
