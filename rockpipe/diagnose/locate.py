"""Locate: stratified posterior predictive checks with multiplicity control.

Each *component* is one (quantity, stratum) pair, e.g. ``("vn_out",
"alpha_in in [20, 40) deg")`` or ``("pass_beyond", "s > 120 m")``, holding a
1-D sample of values (a 0/1 indicator for counts and fractions). The
observed sample of a component is compared with the simulated predictive
sample of the same component:

* effect size: standardized mean difference ``d = (mean_obs - mean_sim) / sd_sim``;
* evidence: a Welch z-test of the means and, for continuous quantities, the
  two-sample Kolmogorov-Smirnov test, combined by Bonferroni
  (``p = min(1, 2 min(p_z, p_KS))``);
* multiplicity: Benjamini-Hochberg over every component of a diagnosis
  (:func:`benjamini_hochberg`).

See docs/diagnose.md ("Locate").
"""

from __future__ import annotations

import logging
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


@dataclass(frozen=True)
class Component:
    """One (quantity, stratum) of a level; ``binary`` for 0/1 indicators (counts, fractions)."""

    quantity: str
    where: str
    binary: bool = False
    #: Numeric position of the stratum along its covariate (for residual plots), e.g. distance [m].
    position: float = float("nan")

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


def component_pvalue(obs: np.ndarray, sim: np.ndarray, binary: bool, extra_var: float = 0.0) -> float:
    """Two-sided p-value of "same distribution": Welch z of the means, combined with KS when continuous.

    With a between-realisation variance (``extra_var`` > 0, an ensemble over random fields) only the
    z-test is used: the recordings come from one realisation, so they are not an i.i.d. sample of
    the ensemble's mixture distribution, which is what KS would test.
    """
    z, _ = welch_z(obs, sim, extra_var)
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
    ``v`` is estimated by the sample variance of the R part means (a slight over-estimate: it also
    holds the Monte Carlo error of each part).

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
        means = []
        for f in part_features:
            a = np.asarray(f.get(c.key, []), float)
            a = a[np.isfinite(a)]
            if len(a) >= 2:
                means.append(float(a.mean()))
        if len(means) >= 2:
            out[c.key] = float(np.var(means, ddof=1)) * (1.0 + 1.0 / len(means))
    return out


def compare_components(obs: dict, sim: dict, components: list[Component], fdr: float = FDR,
                       realisation_var: dict | None = None) -> pd.DataFrame:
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
        ensemble over random-field realisations, :func:`realisation_variance`).

    Returns
    -------
    pandas.DataFrame
        One row per tested component: quantity, where, binary, position, n_obs, n_sim,
        mean_obs, mean_sim, effect_size (standardized mean difference), z, p, q, significant.
    """
    rows = []
    for c in components:
        a = np.asarray(obs.get(c.key, []), float)
        b = np.asarray(sim.get(c.key, []), float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if len(a) < MIN_COUNT or len(b) < 2:   # an observed stratum the model hardly reaches is still tested
            continue
        ev = (realisation_var or {}).get(c.key, 0.0)
        z, _ = welch_z(a, b, ev)
        rows.append({"quantity": c.quantity, "where": c.where, "binary": c.binary, "position": c.position,
                     "n_obs": len(a), "n_sim": len(b), "mean_obs": float(a.mean()), "mean_sim": float(b.mean()),
                     "effect_size": standardized_mean_difference(a, b, c.binary), "z": float(z),
                     "p": component_pvalue(a, b, c.binary, ev)})
    table = pd.DataFrame(rows, columns=["quantity", "where", "binary", "position", "n_obs", "n_sim", "mean_obs",
                                        "mean_sim", "effect_size", "z", "p"])
    table["q"] = benjamini_hochberg(table["p"].to_numpy())
    table["significant"] = table["q"] <= fdr
    return table


def mismatch_list(table: pd.DataFrame) -> list[dict]:
    """The located mismatches (significant components), strongest first, as report entries."""
    sig = table[table["significant"]].sort_values("q")
    return [{"quantity": r.quantity, "where": r.where, "effect_size": round(float(r.effect_size), 4),
             "evidence": {"p": float(r.p), "q": float(r.q), "z": round(float(r.z), 3)},
             "mean_observed": float(r.mean_obs), "mean_simulated": float(r.mean_sim),
             "n_observed": int(r.n_obs), "n_simulated": int(r.n_sim)} for r in sig.itertuples()]


def chi2_discrepancy(obs: dict, sim: dict, components: list[Component],
                     realisation_var: dict | None = None) -> float:
    """Sum over components of the squared Welch z of the means [-] (the synthetic-likelihood deviance).

    ``realisation_var`` as in :func:`compare_components`.
    """
    total = 0.0
    for c in components:
        a = np.asarray(obs.get(c.key, []), float)
        b = np.asarray(sim.get(c.key, []), float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if len(a) < MIN_COUNT:
            continue
        if len(b) < 2:
            total += 25.0      # the model (almost) never reaches an observed stratum: a 5-sigma miss
            continue
        z, _ = welch_z(a, b, (realisation_var or {}).get(c.key, 0.0))
        total += min(float(z) ** 2, 1e4) if np.isfinite(z) else 1e4
    return total
