"""The diagnosis, common to both levels: locate, name, model it, report.

:class:`Diagnosis` runs one level (an object implementing :class:`Level`,
see :mod:`rockpipe.diagnose.trajectory` and :mod:`rockpipe.diagnose.impact`) against observations and returns
a :class:`DiagnosisResult` whose fields are the keys of ``report.json``.
See docs/diagnose.md for the method and its equations.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from rockpipe.errors import InputError

from . import fit as fitmod
from .locate import (FDR, Component, Realisations, chi2_discrepancy, common_shift_test, compare_components,
                     component_z, decorrelated_statistic, detectable_z, mismatch_list, omnibus_test,
                     realisation_check, realisations)
from .name import Candidate, component_moments, rank_candidates

log = logging.getLogger(__name__)

#: Candidates carried to the "model it" stage.
TOP_CANDIDATES = 3
#: Share of the observed mismatch a signature must explain to be carried on.
MIN_SHARE = 0.3
#: Draws (sub-samples of the predictive) of the pointwise log-likelihood.
LOO_DRAWS = 20
#: Omnibus p below which a level that asks for it (``omnibus_routes``) models the candidates although no
#: single check disagrees (:meth:`Diagnosis.run`).
OMNIBUS_ROUTE_P = 0.01
#: Bootstrap resamples of the observations for the parameter interval.
BOOTSTRAP = 40
#: Share of the baseline deviance a mechanism must remove to explain the mismatch.
MIN_DEVIANCE_REMOVED = 0.9
#: Largest standardized mean difference a significant component may keep after the fit.
MAX_RESIDUAL_EFFECT = 0.3
#: Bisection steps of the parameter fit around the grid minimum (2 simulations each).
REFINE = 5
#: Smallest Monte Carlo p-value of the realisation check of an ensemble candidate (:func:`locate.realisation_check`).
#: Its 16 stored realisations give 17 ranks, so a level of 0.2 rejects about one right band in five by
#: construction (seed 6007, one release: right bands at p 0.176 in cases 11 and 12; four releases: the
#: right band of case 2 at 0.118 with goodness-of-fit p 0.1). Since session 8 (0.2 before) it rejects only
#: recordings beyond every stored realisation; the goodness-of-fit test, on 39 new
#: realisations, is the finer test of the same question, and since session 9 it alone decides where
#: the level has one (the trajectory level; the check is still reported, ``realisation_rule``).
MIN_REALISATION_P = 0.1
#: Evaluated parameter values (nearest the deviance minimum) re-fitted in each bootstrap replicate
#: (a level may ask for another count, or ``"all"``, with a ``bootstrap_values`` attribute).
BOOTSTRAP_VALUES = 7
#: Standard errors of the pairwise PSIS-LOO difference by which a random-field ensemble must beat an
#: explaining deterministic candidate to be named (:meth:`Diagnosis._choose`).
ENSEMBLE_MARGIN_SE = 2.0
#: Standard errors of the pairwise PSIS-LOO difference within which another mechanism that also explains
#: the recordings is reported beside the named one as a look-alike (:func:`look_alikes`): the recordings do
#: not tell the two apart, so the report says so instead of letting the ranking look like a finding.
LOOK_ALIKE_SE = 2.0
#: Standard errors of the pairwise PSIS-LOO difference within which explaining candidates of the same
#: kind (ensembles, or deterministic ones) are a tie that the lower deviance after the fit breaks
#: (a level may set its own, ``loo_tie_se``; the trajectory level uses none).
TIE_SE = 2.0
#: Goodness-of-fit test of a fitted candidate (levels with ``replicate_observations``): simulated
#: recording sets at the estimate, and the smallest Monte Carlo p-value of the recordings' deviance.
GOF_SETS = 39
MIN_GOF_P = 0.05
#: Recording sets of the goodness-of-fit test of an ensemble, whose p-value is the Bonferroni combination
#: of two tests (the deviance and the common shift of parallel strata): 79 sets let it fall below 0.05.
ENSEMBLE_GOF_SETS = 79
#: Location search when nothing explains (levels with ``neighbours``): modelled candidates searched
#: (lowest deviance first) and moves per step size.
LOCATION_SEARCHED = 2
LOCATION_MOVES = 2


@dataclass
class GridFit:
    """One candidate's deviance on its evaluated parameter values (:meth:`Diagnosis._grid_fit`)."""

    values: np.ndarray       # evaluated parameter values, increasing
    chi2: list               # deviance of the recordings at each value [-]
    samples: list            # the level's samples at ``values``
    realisation: list        # their realisation variances (:meth:`Diagnosis._realisation_var`), reused
                             # by both intervals rather than recomputed per interval


@dataclass
class Modelled:
    """One candidate simulated on its grid and at its estimate (:meth:`Diagnosis._model`)."""

    entry: dict              # its candidate entry of the report (estimate, checks, loo, ...)
    candidate: Candidate
    fitted: object           # the level's sample simulated at the estimate
    table: object            # component checks of the recordings against ``fitted``
    chi2: float              # deviance of the recordings against ``fitted`` [-]
    grid: GridFit            # its grid fit
    loo: dict                # PSIS-LOO comparison with the baseline (fit.loo_compare)
    ll: np.ndarray = None    # pointwise log-likelihood (draws, observations) of the recordings under ``fitted``
    replicates: list = None  # features of the recording sets simulated at the estimate (goodness of fit)

    @property
    def ensemble(self) -> bool:
        """Whether the fitted model is an ensemble over random-field realisations."""
        return len(getattr(self.fitted, "parts", ())) >= 2


class Level(Protocol):
    """What a level provides to :class:`Diagnosis` (see :mod:`rockpipe.diagnose.trajectory`,
    :mod:`rockpipe.diagnose.impact`)."""

    name: str

    def simulate(self, candidate: Candidate | None, value: float | None, seed: int): ...
    def components(self, observed, baseline) -> list[Component]: ...
    def features(self, sample) -> dict: ...
    def candidates(self) -> list[Candidate]: ...
    def grid(self, candidate: Candidate) -> np.ndarray: ...
    def log_likelihood(self, observed, sample, draws: int) -> np.ndarray: ...
    def resample(self, observed, rng): ...
    def marginals(self, sample) -> dict: ...
    def describe(self) -> dict: ...
    # optional: ``resolution(candidate) -> float | None``, the smallest parameter step the level
    # simulates differently (a bed rebuilt for a value rounded to a step); see Diagnosis._resolution
    # optional: ``location_steps(candidate) -> sequence of float`` and ``neighbours(candidate, step) ->
    # list[Candidate]``: the same mechanism at nearby locations; see Diagnosis._search_location


@dataclass
class DiagnosisResult:
    """Outcome of a diagnosis (the fields are the keys of ``report.json``).

    Attributes
    ----------
    verdict : str
        ``"consistent"`` (no component disagrees), ``"missing_physics"`` (a catalogued mechanism,
        once modelled, makes the observations consistent) or ``"unexplained"``.
    mismatch : list of dict
        Located mismatches: quantity, where, effect_size (standardized mean difference [-]),
        evidence (p, BH q, z).
    mechanism : dict or None
        The named mechanism: name, location, doc, and look_alikes (the other mechanisms that explain
        the observations within :data:`LOOK_ALIKE_SE` standard errors of its PSIS-LOO, :func:`look_alikes`).
    parameters : dict
        Fitted parameter of the named mechanism: name, units, estimate, low, high (95 %), baseline.
    candidates : list of dict
        Every candidate ranked by its signature fit, with its grid fit when it was modelled.
    fit_before, fit_after : dict
        Fit of the baseline and of the fitted model: chi2 (synthetic-likelihood deviance [-]),
        significant components, energy distance per marginal, and the PSIS-LOO comparison.
    calibration : dict or None
        With ``Diagnosis(calibrate=True)`` (one candidate): its parameter fitted whatever the verdict,
        with its 95 % interval, deviance and PSIS-LOO against the baseline (``Diagnosis._calibration``).
    """

    verdict: str
    mismatch: list
    mechanism: dict | None
    parameters: dict
    candidates: list
    fit_before: dict
    fit_after: dict
    level: str = ""
    seed: int = 0
    setup: dict = field(default_factory=dict)
    calibration: dict | None = None
    report_json: Path | None = None
    report_html: Path | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["report_json"] = str(self.report_json) if self.report_json else None
        d["report_html"] = str(self.report_html) if self.report_html else None
        return d


class Diagnosis:
    """Locate, name and model a mismatch between observations and one level's simulation.

    Parameters
    ----------
    level : Level
        The simulator of the level (it caches its simulations, so one ``Diagnosis`` of the same
        level and set-up reuses the baseline, the signatures and the grid simulations).
    seed : int
        Root seed: the baseline uses ``seed``, mechanism ``k``'s simulations ``seed + 1000 (k + 1) + j``,
        the fitted simulations ``seed + 7``, the goodness-of-fit recording sets ``seed + 50000 + j``.
    progress : callable, optional
        ``progress(n_done, what)`` after every simulation.
    top_candidates, refine, bootstrap : int, optional
        Candidates modelled, bisection steps of the fit, bootstrap resamples of the interval
        (defaults :data:`TOP_CANDIDATES`, :data:`REFINE`, :data:`BOOTSTRAP`).
    calibrate : bool or str, optional
        Calibration mode: one candidate's parameter is also fitted when nothing is located, and the
        result's ``calibration`` holds the estimate and its interval. A verdict of "consistent" says the
        recordings do not contradict the described value; the calibration says which values they allow.
        ``True`` for a level with exactly one candidate (e.g. ``mechanisms=["porosity"]``); a string
        picks the candidate by its label (``"zone_dissipation @ zone 2"``) or by a location that only
        one candidate has (``"zone 2"`` with ``mechanisms=["zone_dissipation"]``), so a mechanism located
        by zone or band is calibrated where the user says while the diagnosis still weighs every candidate.
    """

    def __init__(self, level: Level, seed: int = 0, progress=None, *, top_candidates: int = None,
                 refine: int = None, bootstrap: int = None, calibrate: bool = False):
        self._calibrated = calibrated_candidate(level, calibrate)   # the one candidate calibration mode fits
        self.calibrate = self._calibrated is not None
        self.level = level
        self.seed = int(seed)
        self.progress = progress
        self.top_candidates = TOP_CANDIDATES if top_candidates is None else int(top_candidates)
        self.refine = REFINE if refine is None else int(refine)
        self.bootstrap = BOOTSTRAP if bootstrap is None else int(bootstrap)
        self._sims = 0

    def _sim(self, cand, value, seed, what="", fitted=False):
        # a level may simulate the PSIS-LOO predictive at an estimate more richly than its grid points
        # (``simulate_fitted``: the trajectory level's roughness ensemble gets as many boulders per
        # realisation as the baseline has, so the predictive densities are equally sharp)
        sim = getattr(self.level, "simulate_fitted", None) if fitted else None
        out = sim(cand, value, seed) if callable(sim) else self.level.simulate(cand, value, seed)
        self._sims += 1
        if self.progress is not None:
            self.progress(self._sims, what)
        return out

    def _omnibus(self, observed, base, comps, table, realisation_var) -> dict | None:
        """The omnibus test of the per-quantity components (levels with ``component_correlation``), or None.

        Reported, not a verdict: it says whether the checks disagree together when none does alone
        (session 12, post hoc on recorded seed 59: porosity 0.262, no check significant, omnibus p
        0.005). Whether it should lead to modelling is for a recorded benchmark run to show.
        """
        correlate = getattr(self.level, "component_correlation", None)
        if correlate is None:
            return None
        keys, corr = correlate(observed, base, comps, realisation_var)
        z_of = {(q, w): z for q, w, z in zip(table["quantity"], table["where"], table["z"])}
        z = np.array([z_of.get(k, np.nan) for k in keys], float)
        out = omnibus_test(z, corr)
        return {"statistic": round(out["statistic"], 3), "df": round(out["df"], 2), "scale": round(out["scale"], 3),
                "p": float(f"{out['p']:.3g}"), "n_components": out["n_components"]}

    def _detection(self, table) -> dict | None:
        """The level's detection limits at the Benjamini-Hochberg bar of the checks in ``table``, or None."""
        limits = getattr(self.level, "detection_limits", None)
        return limits(detectable_z(max(len(table), 1))) if callable(limits) else None

    def detection(self, observed) -> dict | None:
        """What the design of ``observed`` can resolve: the ``fit_before["detection"]`` of :meth:`run`.

        The baseline and the checks of the recordings as :meth:`run` makes them, without the rest of the
        diagnosis (no candidate is modelled). The limits come from the level's simulations and the
        recordings' count and beds, not from their values; None when the level reports none.
        """
        lv = self.level
        if not callable(getattr(lv, "detection_limits", None)):
            return None
        return self._detection(self._checks(observed)["table"])

    def _checks(self, observed) -> dict:
        """The baseline and the located checks of ``observed`` against it: the start of every diagnosis.

        Keys ``baseline``, ``components``, ``observed_features``, ``baseline_features``, ``realisation``
        (the baseline's realisation variances) and ``table`` (:func:`compare_components`).
        """
        lv = self.level
        base = self._sim(None, None, self.seed, "baseline")
        comps = lv.components(observed, base)
        obs_f, base_f = lv.features(observed), lv.features(base)
        # a baseline made of parts (replicate beds, realisations) is checked with their scatter
        rv0 = self._realisation_var(base, comps)
        return {"baseline": base, "components": comps, "observed_features": obs_f, "baseline_features": base_f,
                "realisation": rv0, "table": compare_components(obs_f, base_f, comps, realisation_var=rv0)}

    def run(self, observed) -> tuple[DiagnosisResult, dict]:
        """Diagnose ``observed``; returns the result and the samples (for the report's figures)."""
        lv = self.level
        checks = self._checks(observed)
        base, comps, rv0, table0 = checks["baseline"], checks["components"], checks["realisation"], checks["table"]
        obs_f, base_f = checks["observed_features"], checks["baseline_features"]
        mismatch = mismatch_list(table0)
        chi2_0 = chi2_discrepancy(obs_f, base_f, comps, rv0)
        samples = {"observed": observed, "baseline": base, "fitted": None, "table_before": table0,
                   "table_after": None, "components": comps}
        ll_base = lv.log_likelihood(observed, base, LOO_DRAWS)
        fit_before = {"chi2": round(chi2_0, 3), "n_components": int(len(table0)),
                      "n_significant": int(table0["significant"].sum()),
                      "energy_distance": fitmod.energy_distances(lv.marginals(observed), lv.marginals(base)),
                      "elpd_loo": None}
        omnibus = self._omnibus(observed, base, comps, table0, rv0)
        if omnibus is not None:
            fit_before["omnibus"] = omnibus
        detection = self._detection(table0)
        if detection:
            # what the design can resolve (simulations only): a consistent verdict rules out no smaller change
            fit_before["detection"] = detection
        # many checks leaning together, none past its bar: a level may ask to model the candidates then;
        # the verdict still needs a mechanism that explains (deviance down, PSIS-LOO up by its SE)
        routed = (not mismatch and omnibus is not None and bool(getattr(lv, "omnibus_routes", False))
                  and omnibus["p"] < OMNIBUS_ROUTE_P)
        if routed:
            omnibus["routed"] = True
        if not mismatch and not routed:
            loo = fitmod.loo_compare(ll_base, ll_base)
            fit_before["elpd_loo"] = loo["elpd_baseline"]
            result = self._result("consistent", mismatch, None, {}, [], fit_before, dict(fit_before))
            if self.calibrate:
                result.calibration = self._calibration(observed, obs_f, comps, chi2_0, ll_base)
            return result, samples

        # -- name: signatures of every candidate ------------------------------------------
        cands = lv.candidates()
        obs_m, base_m = component_moments(obs_f, comps), component_moments(base_f, comps)
        signatures, realisation = {}, {}
        for k, cand in enumerate(cands):
            for j, probe in enumerate(cand.probes):
                sim = self._sim(cand, probe, self._seed(cand, cands, j), f"signature {cand.label}")
                signatures[(cand.label, probe)] = component_moments(lv.features(sim), comps)
                rv = self._realisation_var(sim, comps)
                # the signatures' ranking charges ensembles only (not a level's bed-to-bed model,
                # whose scatter does not grow with the mechanism's parameter)
                if isinstance(rv, Realisations) and getattr(rv, "ensemble", True):
                    realisation[(cand.label, probe)] = rv
        ranked = rank_candidates(obs_m, base_m, signatures, cands, comps, realisation)

        # -- model it: grid fit of the leading candidates -------------------------------------
        by_label = {c.label: c for c in cands}
        modelled = []
        for entry in self._to_model(ranked):
            cand = by_label[f"{entry['mechanism']} @ {entry['location']}"]
            fit = self._grid_fit(cand, cands, obs_f, comps)
            modelled.append(self._model(observed, cand, fit, obs_f, comps, chi2_0, ll_base, entry))

        explaining = [m for m in modelled if m.entry["explains"]]
        if modelled and all(m.ensemble for m in explaining):
            # nothing explains, or only a random-field ensemble does, whose realisation freedom mimics
            # what a deterministic mechanism at a better location would explain (seed 5555 case 1: a
            # forest at s 82-139 m, roughness 0.26 m at band 104-156 m, +330, against the forest moved
            # to band 84.5-143 m, +428)
            explaining += self._search_location(observed, modelled, cands, obs_f, comps, chi2_0, ll_base)
            ranked += [m.entry for m in modelled if m.entry.get("rank") is None]     # the moved locations
        if explaining:
            # the explaining candidates leave at most small residual effects, so their deviances differ
            # by noise: PSIS-LOO decides, with a margin against a random-field ensemble (_choose)
            verdict = "missing_physics"
            chosen = self._choose(explaining)
        elif modelled:
            verdict = "unexplained"
            chosen = min(modelled, key=lambda m: m.chi2)
        else:
            verdict, chosen = "unexplained", None
        cand = chosen.candidate if chosen else None
        if chosen is not None and self.bootstrap > 0:
            # the interval of the chosen candidate only (the bootstrap is the costly part of a diagnosis)
            est = chosen.entry["estimate"]
            est.update(self._bootstrap_interval(observed, chosen.grid, comps, cand.allowed))
            parametric = self._parametric_interval(chosen, comps, cand.allowed)
            if parametric is not None:
                # the union: the resampling interval holds the recordings' sampling error, the
                # parametric one also the unknown realisation and the estimator's own bias
                est["resampling"] = {"low": est["low"], "high": est["high"]}
                est["parametric"] = parametric
                est["low"], est["high"] = min(est["low"], parametric["low"]), max(est["high"], parametric["high"])
                est["interval"] = ("union of the " + est["interval"] + " and the basic parametric bootstrap "
                                   f"({parametric['sets']} recording sets simulated at the estimate, each re-fitted "
                                   "on the evaluated values)")
            self._floor_interval(est, cand)

        fit_after = dict(fit_before)
        if chosen is not None:
            loo, table1 = chosen.loo, chosen.table
            fit_before["elpd_loo"] = loo["elpd_baseline"]
            fit_after = {"chi2": round(chosen.chi2, 3), "n_components": int(len(table1)),
                         "n_significant": int(table1["significant"].sum()),
                         "energy_distance": fitmod.energy_distances(lv.marginals(observed),
                                                                    lv.marginals(chosen.fitted)),
                         "elpd_loo": loo["elpd_fitted"], "loo": loo, "model": cand.label}
            fit_after["improved"] = bool(chosen.chi2 < chi2_0 and loo["elpd_diff"] > 0)
            samples.update(fitted=chosen.fitted, table_after=table1)
        else:
            loo = fitmod.loo_compare(ll_base, ll_base)
            fit_before["elpd_loo"] = loo["elpd_baseline"]
        mechanism, params = None, {}
        if verdict == "missing_physics":
            mechanism = {"name": cand.mechanism, "location": cand.location, "doc": cand.doc,
                         "look_alikes": look_alikes(chosen, explaining)}
            params = {"name": cand.parameter, "units": cand.units, "baseline": cand.baseline,
                      **{k: chosen.entry["estimate"][k] for k in ("estimate", "low", "high", "at_edge")}}
        elif chosen is not None:
            fit_after["closest_candidate"] = chosen.entry["mechanism"] + " @ " + chosen.entry["location"]
        samples["candidate"] = cand
        result = self._result(verdict, mismatch, mechanism, params, ranked, fit_before, fit_after)
        if self.calibrate:
            # the one candidate's fit, reused where it was modelled (and bootstrapped, if chosen)
            done = [m for m in modelled if m.candidate.label == self._calibrated.label]
            m = done[0] if done else None
            result.calibration = self._calibration(observed, obs_f, comps, chi2_0, ll_base, m,
                                                   bootstrapped=m is not None and m is chosen)
        return result, samples

    def _calibration(self, observed, obs_f, comps, chi2_0, ll_base, m: Modelled | None = None,
                     bootstrapped: bool = False) -> dict:
        """The level's one candidate fitted whatever the verdict (calibration mode), with its interval."""
        cand = self._calibrated
        if m is None:
            # seeded from the candidate's place in the whole catalogue, as the main path seeds it, so that
            # the calibration's simulations are the ones a diagnosis modelling it runs (and caches)
            cands = self.level.candidates()
            cand = next(c for c in cands if c.label == cand.label)     # by label: a spec may hold arrays
            fit = self._grid_fit(cand, cands, obs_f, comps)
            m = self._model(observed, cand, fit, obs_f, comps, chi2_0, ll_base)
        est = m.entry["estimate"]
        if self.bootstrap > 0 and not bootstrapped:
            est.update(self._bootstrap_interval(observed, m.grid, comps, cand.allowed))
            self._floor_interval(est, cand)
        # and the profile interval of the deviance, which carries the level's realisation (bed) variance:
        # the bootstrap resamples the recordings only, so where the recordings' own beds scatter more
        # than their impacts it is too narrow (stand-in beds: [0.82, 0.93] for a hidden 0.97)
        profile = fitmod.profile_estimate(m.grid.values, m.grid.chi2, cand.allowed)
        low, high = min(est["low"], profile["low"]), max(est["high"], profile["high"])
        # and a quadratic through the grid widened by its noise: a grid whose every value is a new
        # realisation (porosity rebuilds the beds) has a jagged deviance (4 beds x 50 recordings of a
        # 0.26 bed: 35-77 over 0.167-0.272, the raw profile [0.244, 0.259] around one lucky bed)
        # (the baseline, simulated at the described value, is one more point of it)
        values, chi2 = np.asarray(m.grid.values, float), np.asarray(m.grid.chi2, float)
        if cand.baseline is not None and not np.any(np.isclose(values, cand.baseline)):
            order = np.argsort(np.r_[values, cand.baseline], kind="stable")
            values, chi2 = np.r_[values, cand.baseline][order], np.r_[chi2, chi2_0][order]
        smooth = fitmod.smoothed_profile(values, chi2, cand.allowed)
        if smooth is not None:
            low, high = min(low, smooth["low"]), max(high, smooth["high"])
        return {"mechanism": cand.mechanism, "location": cand.location, "name": cand.parameter,
                "units": cand.units, "baseline": cand.baseline,
                **{k: est[k] for k in ("estimate", "at_edge")}, "low": float(low), "high": float(high),
                "interval": (f"union of the {est.get('interval')}, the deviance profile (chi2_min + 3.84) and a "
                             "quadratic through the grid (smoothed minimum + 3.84 + 2 x its residual rms)"),
                "smoothed": smooth,
                "chi2_fitted": m.entry["chi2_fitted"], "explains": bool(m.entry["explains"]),
                "loo": m.entry["loo"], "grid": m.entry["grid"]}

    def _to_model(self, ranked: list) -> list:
        """Ranked entries carried to the grid fit: the leading :attr:`top_candidates` with a share
        explained of at least :data:`MIN_SHARE`, plus (when the level sets ``model_each_mechanism``)
        the best-ranked location of every other mechanism that reaches that share (or the level's
        ``min_share_each``: the impact level's rolling resistance, a weak linear signature, share
        0.29 on one case, is named once modelled).

        The signature ranking extrapolates linearly from two probe magnitudes; a mechanism whose
        effect is far from linear in its parameter (a dissipative zone near the release, whose
        pass fractions saturate) can rank below several locations of another mechanism although,
        simulated at its fitted value, it is the one that makes the recordings consistent (seed
        5113, cases 5 and 6 of docs/diagnose_runs.md). One grid fit per mechanism costs about 16
        simulations and lets the fit, not the linear ranking, decide. A level's
        ``locations_per_mechanism`` (an int or None for all, or ``{mechanism: n, "*": default}``;
        default 1) models
        that many of each mechanism's best-ranked locations: a forest stand offset from every
        candidate band ranks the band it overlaps most below a neighbouring one (seed 4099, cases 7
        and 11), and a dissipative zone 2 ranked below zones 3 and 1 (seed 8123, case 20).
        """
        out = [e for e in ranked[:self.top_candidates] if e["share_explained"] >= MIN_SHARE]
        if getattr(self.level, "model_each_mechanism", False):
            min_each = getattr(self.level, "min_share_each", MIN_SHARE)
            per = getattr(self.level, "locations_per_mechanism", 1)

            def cap(mechanism):           # None: every location of the mechanism
                n = per.get(mechanism, per.get("*", 1)) if isinstance(per, dict) else per
                return float("inf") if n is None else int(n)

            count = Counter(e["mechanism"] for e in out)
            for e in ranked:        # a leading entry below MIN_SHARE can still be its mechanism's best
                if (e not in out and count[e["mechanism"]] < cap(e["mechanism"])
                        and e["share_explained"] >= min_each):
                    out.append(e)
                    count[e["mechanism"]] += 1
        return out

    def _model(self, observed, cand, fit: GridFit, obs_f, comps, chi2_0, ll_base, entry=None):
        """Estimate, fitted simulation, checks and PSIS-LOO of one candidate from its grid fit."""
        lv = self.level
        entry = {} if entry is None else entry
        est = self._floor_interval(fitmod.profile_estimate(fit.values, fit.chi2, cand.allowed), cand)
        est["interval"] = "profile (chi2_min + 3.84; not bootstrapped: only the chosen candidate is)"
        # the checks, the deviance and the goodness-of-fit test use a simulation like the grid's (the
        # deviance of the fit is on the scale of the grid's and the baseline's: a roughness ensemble
        # with 16 times the boulders has sharper realisation means, and the recordings' own field,
        # which none of them is, scored 846 against 124 on the grid and 444 for the baseline; seed
        # 3301 case 1, the hidden band); the PSIS-LOO predictive may be richer (``simulate_fitted``)
        fitted = self._sim(cand, est["estimate"], self.seed + 7, f"fitted {cand.label}")
        predictive = fitted
        if callable(getattr(lv, "simulate_fitted", None)):
            predictive = self._sim(cand, est["estimate"], self.seed + 7, f"predictive {cand.label}", fitted=True)
        fit_f, rv = lv.features(fitted), self._realisation_var(fitted, comps)
        table1 = compare_components(obs_f, fit_f, comps, realisation_var=rv)
        chi2_1 = chi2_discrepancy(obs_f, fit_f, comps, rv)
        entry["grid"] = {"values": [float(v) for v in fit.values], "chi2": [round(float(c), 3) for c in fit.chi2]}
        entry["estimate"] = est
        entry["chi2_fitted"] = round(chi2_1, 3)
        entry["n_significant_after"] = int(table1["significant"].sum())
        entry["explains"] = explains(table1, chi2_0, chi2_1)
        if isinstance(rv, Realisations) and len(getattr(fitted, "parts", ())) >= 3:
            # an ensemble: per-component checks with the realisation variance tolerate any pattern
            # of shifts; the recordings must also look like one more realisation as a whole
            check = realisation_check(obs_f, [lv.features(p) for p in fitted.parts], [c.key for c in comps])
            entry["realisation_check"] = check
            entry["explains"] = bool(entry["explains"] and check["p"] >= MIN_REALISATION_P)
        bar_p = getattr(lv, "fit_omnibus_p", None)
        if bar_p is not None:
            # a level without a goodness-of-fit test of its own asks the omnibus test of the fit's
            # checks: a mechanism can match every stratified mean within its bar and still leave them
            # leaning together (the impact level's denser boulder fitted as contact damping)
            omnibus = self._omnibus(observed, fitted, comps, table1, rv)
            if omnibus is not None:
                entry["omnibus_after"] = omnibus
                entry["omnibus_rule"] = bool(omnibus["p"] >= float(bar_p))
                entry["explains"] = bool(entry["explains"] and entry["omnibus_rule"])
        gof, replicates = self._goodness_of_fit(observed, cand, est["estimate"], fit_f, rv, comps, chi2_1)
        if gof is not None:
            entry["goodness_of_fit"] = gof
            if isinstance(rv, Realisations):
                # an ensemble: the recordings are a realisation the ensemble does not hold, and the
                # per-component checks' low-rank model (the span of 16 realisations' deviations)
                # cannot represent one, so with sharp simulated means a right fit kept significant
                # components (seed 5555 case 2: lateral mean and spread at 0.43 / 0.21 effect). The
                # goodness-of-fit test scores new realisations against the same ensemble: it asks
                # exactly whether the recordings look like one, and replaces the residual rule. It also
                # replaces the realisation check (since session 9), which asks the same question of the
                # 16 stored realisations: at its floor (p = 1/17) it rejects about one right band in 17
                # by construction; in the recorded runs of seeds 4447, 6733 and 8419 it alone rejected
                # six fits whose goodness of fit passed, four of them right bands (seed 8419 case 11:
                # p 0.059 against goodness of fit 0.725, reported unexplained), and no wrong one of the
                # six would have been named without it.
                entry["residual_rule"] = entry["explains"]
                if "realisation_check" in entry:
                    entry["realisation_rule"] = bool(entry["realisation_check"]["p"] >= MIN_REALISATION_P)
                entry["explains"] = bool(chi2_1 < chi2_0 and gof["p"] >= MIN_GOF_P)
            else:
                entry["explains"] = bool(entry["explains"] and gof["p"] >= MIN_GOF_P)
        ll = lv.log_likelihood(observed, predictive, LOO_DRAWS)
        loo = fitmod.loo_compare(ll_base, ll)
        entry["loo"] = {"elpd_diff": loo["elpd_diff"], "dse": loo["dse"]}
        # a mechanism that matches every stratified mean but predicts the recordings worse than the
        # baseline (a denser boulder mimicked by contact damping), or better by less than the standard
        # error of the difference (a zone 2 factor of 0.013 for an offset forest: +5.2, SE 7.1), has
        # not explained them
        # how many standard errors a level asks for (``loo_improvement_ses``; 1 unless it says otherwise)
        bar = float(getattr(lv, "loo_improvement_ses", 1.0))
        entry["loo_improves"] = bool(loo["elpd_diff"] > max(bar * loo["dse"], 0.0))
        entry["explains"] = bool(entry["explains"] and entry["loo_improves"])
        if est["at_edge"] and not getattr(lv, "edge_estimate_explains", True):
            # the deviance still falls at the last value the level can simulate: the mechanism at its
            # limit only approaches the recordings (the impact level's denser boulder fitted as porosity
            # at the loosest bed, seed 31 cases 0 and 7), which is not an estimate
            entry["explains"] = False
            entry["edge_estimate"] = True
        return Modelled(entry, cand, fitted, table1, chi2_1, fit, loo, ll, replicates)

    def _choose(self, explaining: list) -> Modelled:
        """The named candidate among those that explain: the highest PSIS-LOO, unless an ensemble.

        The explaining candidates leave at most small residual effects, so their deviances differ by
        noise; PSIS-LOO charges a random-field ensemble for its realisation freedom only in part (a
        finite ensemble whose realisations each can displace the recordings' cloud), and a weak
        forest's shortened runout is mimicked by a low-amplitude rough band whose best realisation
        shortens it too (seed 5555 case 0: roughness 0.24 m +22.6, the forest +15.9; pairwise 6.7,
        SE 5.6). The LOO score does not charge a realisation effect that the other recordings
        determine (:func:`rockpipe.diagnose.trajectory.realisation_shifts`), so an ensemble is named
        over an explaining deterministic candidate only when it predicts better by more than
        :data:`ENSEMBLE_MARGIN_SE` standard errors of their pairwise difference (the k-standard-error
        rule of model selection, applied against the more flexible model); otherwise the best
        deterministic one is.

        Among candidates of the chosen one's kind, those within :data:`TIE_SE` standard errors of
        its PSIS-LOO (pairwise) are a tie, broken by the lowest deviance after the fit (entries get
        ``loo_vs_leader``): roughness bands that all explain differ in PSIS-LOO by less than the
        noise of their realisations' shifts (seed 6421, roughness cases re-run in session 6: the
        LOO leader was the right band in 2 of 6, the lowest deviance in 5 of 6), and at the impact
        level a grain shape led a contact damping of 0.60 by 0.9 nats with a higher deviance.
        Each candidate's entry gets ``loo_vs_chosen`` (elpd difference and SE to the named one).
        """
        pairs = {}

        def versus(ref, m) -> dict:                 # one pairwise comparison per pair (ties, then the chosen)
            if (id(ref), id(m)) not in pairs:
                cmp = fitmod.loo_compare(ref.ll, m.ll, names=("reference", "other"))
                pairs[id(ref), id(m)] = {"elpd_diff": cmp["elpd_diff"], "dse": cmp["dse"]}
            return dict(pairs[id(ref), id(m)])

        best = max(explaining, key=lambda m: m.loo["elpd_diff"])
        plain = [m for m in explaining if not m.ensemble]
        chosen = best
        if best.ensemble and plain:
            alt = max(plain, key=lambda m: m.loo["elpd_diff"])
            cmp = fitmod.loo_compare(alt.ll, best.ll, names=("deterministic", "ensemble"))
            if not cmp["elpd_diff"] > ENSEMBLE_MARGIN_SE * cmp["dse"]:
                chosen = alt
        # candidates of the same kind that PSIS-LOO cannot tell from the leader (within TIE_SE standard
        # errors of their pairwise difference) are told apart by the deviance of their fit: three
        # roughness bands that all explain differ in PSIS-LOO by less than the noise of one
        # realisation's shift, and the leader was the wrong band in 4 of 6 roughness cases of seed
        # 6421 re-run in session 6 where the lowest deviance was right in 5
        ties = [m for m in explaining if m is not chosen and m.ensemble == chosen.ensemble]
        for m in ties:
            m.entry["loo_vs_leader"] = versus(chosen, m)
        tie_se = float(getattr(self.level, "loo_tie_se", TIE_SE))
        tied = [chosen] + [m for m in ties if m.entry["loo_vs_leader"]["elpd_diff"]
                           > -tie_se * m.entry["loo_vs_leader"]["dse"]]
        chosen = min(tied, key=lambda m: m.chi2)
        for m in explaining:
            if m is not chosen:
                m.entry["loo_vs_chosen"] = versus(chosen, m)
        return chosen

    def _goodness_of_fit(self, observed, cand, value, fit_f, rv, comps, chi2_obs) -> tuple[dict | None, list]:
        """Could the recordings have come from the fitted model? A parametric-bootstrap test.

        Returns the test's report entry (None when the level cannot replicate recordings) and the
        features of the simulated recording sets, which also give the parameter's parametric
        bootstrap interval (:meth:`_parametric_interval`).

        The "explains" rule is relative (most of the baseline's deviance removed, small residual
        effects): a strong mismatch that a wrong mechanism only half mimics passes it with a
        deviance several times what recordings of the fitted model itself give (a sideways tilt of
        2.2 deg fitted as terrain roughness: deviance 3668 before, 164 after, where recordings of
        a model score about 18). The level simulates :data:`GOF_SETS` recording sets like the
        observed ones at the estimate (an ensemble candidate: each on a new random-field
        realisation), each is scored against the same fitted sample, and
        ``p = (1 + #{s_j >= s_obs}) / (GOF_SETS + 1)``. The recordings' statistic is that of a fit to
        them, so the test is conservative for the right mechanism. Levels without
        ``replicate_observations`` (the impact level: a recording set is a DEM campaign) skip it.

        The statistic ``s`` of a deterministic candidate is the decorrelated distance of the
        component z from the reference sets' (:func:`locate.decorrelated_statistic`: Mahalanobis
        with their shrunk correlation, their own distances left out one at a time). Until session 8
        it was the deviance, the sum of squared z, which counts a direction as often as there are
        correlated components along it: the right zone of seed 6007 case 6 failed at p 0.025 on a
        narrow lateral spread counted four times (the stops' spread and dispersion, the crossing
        dispersion at two lines; 0.05 decorrelated). An ensemble keeps the deviance (with its
        realisation variance ``rv``): its reference sets differ mostly by their random field, whose
        effect on the components is far from Gaussian (a field deflects the whole cloud or it does
        not), and 39 sets do not estimate that covariance; measured on the stored fits of seed 6007,
        the decorrelated distance failed the right band of roughness case 11 (p 0.025, 0.125 with
        the deviance) and did not stop the side slope of case 10 either (0.25). Where the level
        declares families of parallel strata (``common_shift_groups``: the lateral position of each
        release's cloud) and switches the test on (``common_shift_gof``, on for the trajectory level
        since session 9), an ensemble also gets the common-shift test (:func:`locate.common_shift_test`,
        a scale-free t-ratio: do the clouds move alike?), on :data:`ENSEMBLE_GOF_SETS` sets, and its
        p-value is twice the smaller of the two (Bonferroni). The deviance alone passed three side
        slopes fitted as roughness at 0.57-1.22 m in the blind run of seed 4447: at those amplitudes
        new fields spread the deviance so widely (median 957, 95 % 2025) that a tilt hides in it.
        """
        make = getattr(self.level, "replicate_observations", None)
        if not callable(make) or GOF_SETS < 1:
            return None, []
        ensemble = isinstance(rv, Realisations)
        groups = getattr(self.level, "common_shift_groups", None)
        groups = groups(comps) if ensemble and callable(groups) and getattr(self.level, "common_shift_gof", False) \
            else {}
        sets = make(observed, cand, value, ENSEMBLE_GOF_SETS if groups else GOF_SETS, self.seed + 50_000)
        feats = [self.level.features(s) for s in sets]
        out = {"chi2": round(float(chi2_obs), 3), "sets": int(len(sets))}
        if ensemble:
            ref = np.array([chi2_discrepancy(f, fit_f, comps, rv) for f in feats])
            p_dev = (1 + int(np.sum(ref >= chi2_obs))) / (len(ref) + 1)
            out.update(statistic="deviance", value=round(float(chi2_obs), 3), p=p_dev)
            if groups:
                # a field moves each release's cloud its own way, a global effect all of them alike
                shift = common_shift_test(component_z(self.level.features(observed), fit_f, comps),
                                          np.array([component_z(f, fit_f, comps) for f in feats]), groups)
                out["common_shift"] = {"statistic": round(shift["statistic"], 3), "p": shift["p"],
                                       "group": shift["group"], "p_deviance": p_dev}
                out["p"] = min(1.0, 2.0 * min(p_dev, shift["p"]))     # Bonferroni over the two tests
        else:
            d = decorrelated_statistic(component_z(self.level.features(observed), fit_f, comps),
                                       np.array([component_z(f, fit_f, comps) for f in feats]))
            ref = d["reference"]
            out.update(statistic="decorrelated", value=round(d["statistic"], 3), p=d["p"],
                       components=d["components"], shrinkage=round(d["shrinkage"], 3))
        out["reference"] = {"median": round(float(np.median(ref)), 3), "q95": round(float(np.percentile(ref, 95)), 3)}
        return out, feats

    def _search_location(self, observed, modelled, cands, obs_f, comps, chi2_0, ll_base) -> list:
        """When no deterministic modelled candidate explains the mismatch, move the locations of the closest ones.

        The candidate locations are a fixed, coarse set (bands of a third of the runout, a sixth
        apart). A forest stand offset from every band can be explained by none of them: its edges
        sit on the other side of an evaluation line, or it is longer than a band (seed 4099, cases 7
        and 11: one or six significant components left). For the :data:`LOCATION_SEARCHED`
        modelled candidates with the lowest deviance that the level can move (``location_steps``),
        the best of the ``neighbours`` (same mechanism, band moved or resized by the step) replaces
        the candidate while its fitted deviance falls, up to :data:`LOCATION_MOVES` times per step;
        trial locations are fitted with the seed of the candidate they start from (common random
        numbers: locations compared on the same boulders). The search runs only when nothing
        explains, because on a case that is already explained the deviance over band edges is too
        flat to move them reliably (tried: a forest at 39-91 m named at 26-78 m was moved to
        26-65 m, away from it).

        Returns the :class:`Modelled` moved candidates that explain (appended to ``modelled``,
        their entries marked ``location_search``).
        """
        nb, steps = getattr(self.level, "neighbours", None), getattr(self.level, "location_steps", None)
        if not callable(nb) or not callable(steps):
            return []
        movable = [m for m in sorted(modelled, key=lambda m: m.chi2) if steps(m.candidate)][:LOCATION_SEARCHED]
        found = []
        for m in movable:
            start = m.candidate
            best_c, best_d, seen, path, best = start, min(m.entry["grid"]["chi2"]), {start.label}, [], None
            for step in steps(start):
                for _ in range(LOCATION_MOVES):
                    trial = [c for c in nb(best_c, step) if c.label not in seen]
                    if not trial:
                        break
                    fits = []
                    for c in trial:
                        seen.add(c.label)
                        f = self._grid_fit(c, cands, obs_f, comps, seed_of=start)
                        fits.append((float(np.min(f.chi2)), c, f))
                    top = min(fits, key=lambda f: f[0])
                    if not top[0] < best_d:
                        break
                    best_d, best_c, best = top[0], top[1], top
                    path.append({"location": top[1].location, "chi2_min": round(top[0], 3)})
            search = {"from": start.location, "tried": len(seen) - 1, "path": path}
            m.entry["location_search"] = search
            if best is None:
                continue
            _, c, fit = best
            # the signature scores (share explained, AIC) are the starting location's
            model_keys = ("grid", "estimate", "chi2_fitted", "n_significant_after", "explains", "loo",
                          "loo_improves", "realisation_check", "location_search")
            entry = {**{k: v for k, v in m.entry.items() if k not in model_keys}, "location": c.location,
                     "rank": None, "location_search": {**search, "moved_from": start.location}}
            moved = self._model(observed, c, fit, obs_f, comps, chi2_0, ll_base, entry)
            modelled.append(moved)
            search["to"], search["explains"] = c.location, moved.entry["explains"]
            if moved.entry["explains"]:
                found.append(moved)
        return found

    def _grid_fit(self, cand, cands, obs_f, comps, seed_of=None) -> GridFit:
        """Deviance on the level's grid, then :data:`REFINE` bisection steps around the minimum.

        Every simulation of one candidate uses the same seed (common random numbers), so the deviance
        is a smooth function of the parameter and its minimum is not moved by Monte Carlo noise.
        ``seed_of``: use that candidate's seed (a moved location, :meth:`_search_location`).
        """
        lv = self.level
        seed = self._seed(cand if seed_of is None else seed_of, cands, 10)
        res = self._resolution(cand)
        values, feats, rvs = [], [], []

        sims = []

        def add(v):
            sim = self._sim(cand, float(v), seed, f"fit {cand.label}")
            values.append(float(v))
            sims.append(sim)
            feats.append(lv.features(sim))
            rvs.append(self._realisation_var(sim, comps))

        for v in lv.grid(cand):
            add(v)
        for _ in range(self.refine):
            order = np.argsort(values)
            x = np.asarray(values)[order]
            c = np.array([chi2_discrepancy(obs_f, feats[k], comps, rvs[k]) for k in order])
            i = int(np.argmin(c))
            lo_a, hi_a = cand.allowed
            left = x[i - 1] if i > 0 else max(lo_a, x[i] - (x[1] - x[0]))
            right = x[i + 1] if i < len(x) - 1 else min(hi_a, x[i] + (x[-1] - x[-2]))
            for v in (0.5 * (left + x[i]), 0.5 * (x[i] + right)):
                # below the level's resolution a new value only re-simulates the same beds
                if lo_a <= v <= hi_a and min(abs(v - u) for u in values) > max(1e-6 * (hi_a - lo_a),
                                                                              0.5 * res):
                    add(v)
        order = np.argsort(values)
        return GridFit(values=np.asarray(values)[order],
                       chi2=[chi2_discrepancy(obs_f, feats[k], comps, rvs[k]) for k in order],
                       samples=[sims[k] for k in order], realisation=[rvs[k] for k in order])

    def _bootstrap_interval(self, observed, fit: GridFit, comps, allowed) -> dict:
        """95 % percentile interval of the estimate over bootstrap resamples.

        The components overlap (every observation is in the "all" stratum and in one stratum of each
        covariate), so the deviance is not a chi-square of independent terms and a fixed
        ``chi2_min + 3.84`` rule would give too narrow an interval. Each replicate resamples the
        observations and, with one shared index draw (so the common random numbers of the grid are
        kept), the simulated samples of the grid, then re-fits: the interval holds both the
        sampling error of the recordings and the Monte Carlo error of the simulations.
        """
        lv = self.level
        rng = np.random.default_rng(self.seed + 99)
        grid, grid_s, rvs, dev = fit.values, fit.samples, fit.realisation, fit.chi2
        # the re-fit of a replicate only sees the evaluated values nearest the minimum (the bisection
        # steps crowd them there): the far grid values cost a re-featurisation each and rarely win
        # (a level whose resamples can move the minimum far asks for more, ``bootstrap_values``)
        i0 = int(np.argmin(dev))
        n_keep = getattr(lv, "bootstrap_values", BOOTSTRAP_VALUES)
        n_keep = len(grid) if n_keep == "all" else int(n_keep)
        keep = np.sort(np.argsort(np.abs(np.arange(len(grid)) - i0), kind="stable")[:n_keep])
        grid, grid_s, rvs = np.asarray(grid)[keep], [grid_s[k] for k in keep], [rvs[k] for k in keep]
        ests = []
        for _ in range(self.bootstrap):
            ob_f = lv.features(lv.resample(observed, rng))
            sim_seed = int(rng.integers(0, 2**31))
            c = [chi2_discrepancy(ob_f, lv.features(lv.resample(gs, np.random.default_rng(sim_seed))), comps, rv)
                 for gs, rv in zip(grid_s, rvs)]
            ests.append(fitmod.profile_estimate(grid, c, allowed)["estimate"])
        lo, hi = np.percentile(ests, [2.5, 97.5])
        # the resolution of the evaluated values around the minimum is a floor of the uncertainty
        i = int(np.argmin([dev[k] for k in keep]))
        step = 0.5 * max(grid[min(i + 1, len(grid) - 1)] - grid[i], grid[i] - grid[max(i - 1, 0)])
        lo, hi = min(lo, grid[i] - step), max(hi, grid[i] + step)
        return {"low": float(max(lo, allowed[0])), "high": float(min(hi, allowed[1])),
                "interval": f"bootstrap percentile ({self.bootstrap} resamples over the {len(grid)} evaluated values "
                            f"nearest the minimum), at least +/- half the local grid step"}

    def _parametric_interval(self, m: Modelled, comps, allowed) -> dict | None:
        """Basic parametric-bootstrap 95 % interval of ``m``'s estimate, or None without recording sets.

        The recording sets of the goodness-of-fit test were simulated at the estimate (an ensemble
        candidate: each on a new random field); each is re-fitted like the recordings, on the same
        evaluated values, and the interval is ``[2 e - q97.5, 2 e - q2.5]`` of the re-fits. Why: the
        resampling bootstrap (:meth:`_bootstrap_interval`) keeps the recordings' own random field,
        which is the largest uncertainty of a roughness amplitude; and the deviance of an ensemble is
        noisy along the parameter (trajectories are chaotic in the field's amplitude), so the
        bisection steps crowd around a lucky minimum. Measured before this was added (session 9, six
        development fits): resampling intervals 0.32-0.38 m and 0.858-0.886 m for roughness of 0.63
        and 0.668 m; the basic parametric interval held the truth in 5 of 6 roughness and forest fits
        ([0.579, 1.249] m for 0.668 m), the percentile interval in 4.
        """
        feats = m.replicates or []
        if len(feats) < 19 or m.grid is None or len(m.grid.values) < 3:
            return None
        grid_f = [self.level.features(gs) for gs in m.grid.samples]
        refits = np.array([fitmod.profile_estimate(m.grid.values, [chi2_discrepancy(f, gf, comps, rv)
                                                                   for gf, rv in zip(grid_f, m.grid.realisation)],
                                                   allowed)["estimate"]
                           for f in feats])
        e = float(m.entry["estimate"]["estimate"])
        q_lo, q_mid, q_hi = np.percentile(refits, [2.5, 50, 97.5])
        return {"low": float(max(allowed[0], 2 * e - q_hi)), "high": float(min(allowed[1], 2 * e - q_lo)),
                "refit_median": float(q_mid), "refit_q2.5": float(q_lo), "refit_q97.5": float(q_hi),
                "sets": int(len(refits))}

    def _resolution(self, cand) -> float:
        """The level's parameter resolution for ``cand`` [units of the parameter] (0 when it has none).

        A level that builds a soil bed for a parameter value rounded to a step (porosity 0.005,
        clump elongation 1) simulates every value within that step identically: refining the fit
        below it adds nothing, and an interval narrower than it would claim a precision the
        simulations never had.
        """
        fn = getattr(self.level, "resolution", None)
        r = fn(cand) if callable(fn) else None
        return float(r) if r else 0.0

    def _floor_interval(self, est: dict, cand) -> dict:
        """Widen ``est``'s interval to at least +- half the level's resolution around the estimate."""
        half = 0.5 * self._resolution(cand)
        if half > 0:
            lo_a, hi_a = cand.allowed
            est["low"] = float(max(lo_a, min(est["low"], est["estimate"] - half)))
            est["high"] = float(min(hi_a, max(est["high"], est["estimate"] + half)))
            est["resolution"] = 2 * half
        return est

    def _realisation_var(self, sample, comps) -> Realisations | dict | None:
        """Per-realisation component means of an ensemble sample, or the level's ``bed_variance``
        ``{component key: variance of the mean}`` of a sample spread over a few beds (else None).

        An ensemble over random fields (``sample.parts``) predicts the mean of one unknown
        realisation only up to the realisations' scatter; see :class:`locate.Realisations`.
        """
        parts = getattr(sample, "parts", ())
        if len(parts) < 2:
            # a level whose samples are spread over a few beds (the impact level) gives the
            # bed-to-bed variance of each component mean as a plain {key: variance} dict
            fn = getattr(self.level, "bed_variance", None)
            return fn(sample, comps) if callable(fn) else None
        return realisations([self.level.features(p) for p in parts], comps)

    def _seed(self, cand, cands, j):
        return self.seed + 1000 * (cands.index(cand) + 1) + j

    def _result(self, verdict, mismatch, mechanism, params, ranked, before, after) -> DiagnosisResult:
        return DiagnosisResult(verdict=verdict, mismatch=mismatch, mechanism=mechanism, parameters=params,
                               candidates=ranked, fit_before=before, fit_after=after, level=self.level.name,
                               seed=self.seed, setup=self.level.describe())


def calibrated_candidate(level, calibrate) -> Candidate | None:
    """The candidate that calibration mode fits (:class:`Diagnosis` ``calibrate``), None when it is off.

    >>> from types import SimpleNamespace
    >>> zones = [Candidate("zone_dissipation", f"zone {z}", "factor", "-", 1.0, (0.05, 1.0), (), "") for z in (1, 2)]
    >>> level = SimpleNamespace(candidates=lambda: zones)
    >>> calibrated_candidate(level, "zone 2").label, calibrated_candidate(level, False)
    ('zone_dissipation @ zone 2', None)
    >>> calibrated_candidate(level, True)
    Traceback (most recent call last):
    ...
    rockpipe.errors.InputError: calibrate = '2 candidates' is not allowed: expected exactly one candidate ...
    """
    if isinstance(calibrate, (bool, np.bool_)):
        if not calibrate:
            return None
        cands = level.candidates()
        if len(cands) != 1:
            raise InputError("calibrate", f"{len(cands)} candidates",
                             "exactly one candidate (one mechanism at one location, e.g. mechanisms=['porosity']), "
                             "or the label or location of one of: " + ", ".join(c.label for c in cands))
        return cands[0]
    if not isinstance(calibrate, str):
        raise InputError("calibrate", calibrate, "true, false, or a candidate's label or location")
    cands = level.candidates()
    picked = [c for c in cands if c.label == calibrate] or [c for c in cands if c.location == calibrate]
    if len(picked) != 1:
        raise InputError("calibrate", calibrate, ("the label or the location of exactly one candidate: "
                                                  + ", ".join(c.label for c in cands)) if cands else "a level with candidates")
    return picked[0]


def look_alikes(chosen: Modelled, explaining: list, se: float = None) -> list[dict]:
    """The other mechanisms that explain the recordings about as well as the named one.

    Each explaining candidate of another mechanism whose PSIS-LOO is within ``se`` (default
    :data:`LOOK_ALIKE_SE`) standard errors of the chosen one's (``loo_vs_chosen``, set by
    :meth:`Diagnosis._choose`), the best location per mechanism, best first: its name, location,
    fitted parameter and the pairwise elpd difference (look-alike - named) with its SE. A candidate
    of the named mechanism at another location is not a look-alike (the location is what differs).
    """
    se = LOOK_ALIKE_SE if se is None else float(se)
    out = {}
    for m in explaining:
        cmp = m.entry.get("loo_vs_chosen")
        if m is chosen or m.candidate.mechanism == chosen.candidate.mechanism or cmp is None:
            continue
        if cmp["elpd_diff"] > -se * cmp["dse"]:
            prev = out.get(m.candidate.mechanism)
            if prev is None or cmp["elpd_diff"] > prev["elpd_diff"]:
                est = m.entry.get("estimate") or {}
                out[m.candidate.mechanism] = {
                    "name": m.candidate.mechanism, "location": m.candidate.location,
                    "parameter": m.candidate.parameter, "units": m.candidate.units,
                    "estimate": est.get("estimate"), "low": est.get("low"), "high": est.get("high"),
                    "elpd_diff": cmp["elpd_diff"], "dse": cmp["dse"]}
    return sorted(out.values(), key=lambda e: -e["elpd_diff"])


def explains(table_after, chi2_before: float, chi2_after: float) -> bool:
    """Whether a modelled mechanism explains the mismatch.

    It must lower the deviance, predict the recordings better than the baseline (PSIS-LOO difference
    above its standard error, applied in :meth:`Diagnosis._model`) and either leave no significant
    component at all, or remove at least :data:`MIN_DEVIANCE_REMOVED` of the baseline's deviance and leave no
    significant component with an effect size of :data:`MAX_RESIDUAL_EFFECT` or more (precise
    recordings can still detect a small residual offset: that is an estimate off by a little, not
    missing physics). An ensemble candidate must also pass the realisation check
    (:data:`MIN_REALISATION_P`, applied in :meth:`Diagnosis._model`).
    """
    if not chi2_after < chi2_before or chi2_before <= 0:
        return False
    if not table_after["significant"].any():
        return True
    if 1.0 - chi2_after / chi2_before < MIN_DEVIANCE_REMOVED:
        return False
    sig = table_after[table_after["significant"]]
    return bool((sig["effect_size"].abs() < MAX_RESIDUAL_EFFECT).all())


def write_json(result: DiagnosisResult, path: Path) -> Path:
    """Write ``report.json`` (NaN and numpy scalars made JSON-safe)."""
    def clean(o):
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, (np.floating, float)):
            return None if not np.isfinite(o) else float(o)
        if isinstance(o, np.integer):
            return int(o)
        if isinstance(o, (np.bool_,)):
            return bool(o)
        if isinstance(o, Path):
            return str(o)
        return o
    d = result.to_dict()
    d["fdr"] = FDR
    path.write_text(json.dumps(clean(d), indent=2, sort_keys=False))
    return path
