"""Impact level: recorded single impacts against the DEM model of the described soil and boulder.

Observations (:func:`read_impact_observations`): one row per impact with
``v_in`` [m/s], ``alpha_in`` [deg from the surface], ``omega_in`` [rad/s],
``vt_out``, ``vn_out`` [m/s], optional ``omega_out`` [rad/s],
``boulder_radius`` [m], ``id``, optional ``bed`` (the bed or test site of
the impact: with :attr:`ImpactLevel.bed_scatter` on, the tests add the
bed-to-bed variance of the means, :meth:`ImpactLevel.bed_variance`). The set-up is an
:class:`rockpipe.diagnose.impact_sim.ImpactSetup` (``SETUP.toml``).

The predictive sample of a model is the DEM's response to the *observed*
incident conditions, each simulated ``replicates`` times
(:func:`rockpipe.diagnose.impact_sim.simulate_impacts`; a stand-in
simulator with the same signature can be injected, e.g. in unit tests).
With the DEM, replicate r runs on bed r of the set-up (bed seed
``bed_seed + r``), the same beds for every simulation of the level (common
random numbers: a mechanism that acts during impacts only is simulated on
the baseline's very beds, and its signature is free of bed-to-bed noise),
at impact points drawn from the simulation's seed (``seed + 100000 r``).
Spreading the replicates over beds also puts the bed-to-bed scatter of a
small bed into the predictive. A stand-in without a ``bed_seed`` argument
gets all replicates in one call.

Quantities: vt_out, vn_out, omega_out (when recorded) and the normal
restitution ``e_n = vn_out / (v_in sin alpha_in)``; strata: all, and
tertiles of alpha_in, v_in, omega_in and boulder_radius (those that vary;
one stratum per value when a covariate takes at most 6 values).
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from rockpipe.errors import InputError

from .fit import robust_log_density
from .locate import (Component, Realisations, detection_limit, directional_expected_z, read_observed_table,
                     realisations)
from .name import Candidate

log = logging.getLogger(__name__)

REQUIRED = ("v_in", "alpha_in", "omega_in", "vt_out", "vn_out")
OUTPUTS = ("vt_out", "vn_out", "omega_out", "e_n")
COVARIATES = ("alpha_in", "v_in", "omega_in", "boulder_radius")
#: Strata per covariate (quantile bins of the observed conditions).
N_BINS = 3
#: A covariate with at most this many distinct values gets one stratum per value.
MAX_LEVELS = 6
#: Seed offset between the replicates of one simulation (impact points).
REPLICATE_SEED_STEP = 100_000
#: Recorded conditions simulated on each scatter bed, at least (:meth:`ImpactLevel._scatter_conditions`).
SCATTER_CONDITIONS = 192
#: A check of a detection limit (:meth:`ImpactLevel._checked_limit`) whose expected z is within this
#: fraction of the z needed confirms the limit: the checks stop.
LIMIT_CONFIRMED = 0.25
#: Offset of the bed seeds (and of the impact-point seeds) of independent bed set s >= 1
#: (:meth:`ImpactLevel.simulate`'s ``bed_set``): bed r of set s has seed ``bed_seed + LIMIT_BED_SET_STEP s + r``,
#: far from the described beds and scatter beds (``bed_seed`` + 0-29) and from the benchmark's recording
#: beds (seeds of a million and more).
LIMIT_BED_SET_STEP = 10_000
#: Recording resolution of the reflected velocities [m/s] and spin [rad/s] (standard deviation of a
#: Gaussian recording error) added to the predictive covariance of the PSIS-LOO scores.
RESOLUTION = {"vt_out": 0.1, "vn_out": 0.1, "omega_out": 0.5}
#: Weight of the broad component of the PSIS-LOO predictive (robust to an outlying recording).
OUTLIER = 0.01
#: Optional column of the recordings (and of the simulated samples): the bed (test site) of each impact.
BED = "bed"
#: Forms of the bed term (:attr:`ImpactLevel.bed_model`).
BED_MODELS = ("diagonal", "share", "lowrank")
#: Quantity name of the directional components (:meth:`ImpactLevel.signature_weights`).
SIGNATURE = "signature"
#: Seed of the second baseline the probes' signatures are measured from (same beds, other impact points):
#: a signature taken against the tested baseline itself would share its sampling error with the test's
#: ``mean(observed) - mean(baseline)`` and bias the directional z away from 0 under the null.
SIGNATURE_BASE_SEED = 999


def read_impact_observations(source) -> pd.DataFrame:
    """Recorded impacts from a CSV path or a DataFrame, validated (schema in docs/diagnose.md)."""
    df = read_observed_table(source)
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise InputError(f"observed column '{missing[0]}'", "missing", f"the columns {list(REQUIRED)}")
    for c in REQUIRED + tuple(c for c in ("omega_out", "boulder_radius") if c in df.columns):
        df[c] = pd.to_numeric(df[c], errors="coerce")
        if not np.isfinite(df[c]).all():
            raise InputError(f"observed {c}", f"row {int(np.nonzero(~np.isfinite(df[c]))[0][0])}", "finite numbers")
    if ((df["v_in"] <= 0) | (df["v_in"] > 200)).any():
        raise InputError("observed v_in", float(df["v_in"].min()), "0 < v_in <= 200 m/s")
    if ((df["alpha_in"] <= 0) | (df["alpha_in"] > 90)).any():
        raise InputError("observed alpha_in", float(df["alpha_in"].min()), "0 < alpha_in <= 90 deg")
    if "boulder_radius" in df and (df["boulder_radius"] <= 0).any():
        raise InputError("observed boulder_radius", float(df["boulder_radius"].min()), "> 0 m")
    if len(df) < 10:
        raise InputError("observed rows", len(df), "at least 10 recorded impacts")
    return df.reset_index(drop=True)


def take_off_slip(df: pd.DataFrame, radius) -> np.ndarray:
    """Slip of the boulder's contact point at take-off, ``vt_out - R_b omega_out`` [m/s] (0: rolling).

    ``radius`` R_b [m], scalar or per row (``boulder_radius``).
    """
    return df["vt_out"].to_numpy(float) - np.asarray(radius, float) * df["omega_out"].to_numpy(float)


def outgoing_angle(df: pd.DataFrame) -> np.ndarray:
    """Reflection angle from the surface, ``atan2(vn_out, vt_out)`` [deg] (90: straight up)."""
    return np.degrees(np.arctan2(df["vn_out"].to_numpy(float), df["vt_out"].to_numpy(float)))


def between_bed_share(groups) -> float:
    """Share of the bed-to-bed variance in a quantity, ``rho = tau^2 / sigma^2`` [-] (method of moments).

    Model: an impact's output on bed b is ``mu + u_b + e``, ``u_b`` one draw per bed (its packing
    near the impact points) of variance ``tau^2``, ``e`` of variance ``sigma^2``. With beds of
    ``n_b`` impacts, the variance of the bed means exceeds ``mean(sigma^2 / n_b)`` by ``tau^2``.
    Three beds give 2 degrees of freedom per component, so ``rho`` is pooled over the components
    of one quantity (its strata), assuming ``tau^2`` proportional to ``sigma^2`` there.

    Parameters
    ----------
    groups : iterable of list of ndarray
        For each (sample, component): the component's values on each bed [unit of the quantity].

    Returns
    -------
    float
        ``max(0, sum_g (B_g - 1) (var(bed means) - mean(s2 / n_b)) / sum_g (B_g - 1) s2)`` over the
        groups with at least 2 beds of at least 2 values (0 when there are none).
    """
    num = den = 0.0
    for beds in groups:
        beds = [np.asarray(b, float)[np.isfinite(b)] for b in beds]
        beds = [b for b in beds if len(b) >= 2]
        if len(beds) < 2:
            continue
        n = np.array([len(b) for b in beds], float)
        s2 = float(np.sum([(len(b) - 1) * b.var(ddof=1) for b in beds]) / np.sum(n - 1))
        if s2 <= 0:
            continue
        means = np.array([b.mean() for b in beds])
        num += (len(beds) - 1) * (means.var(ddof=1) - float(np.mean(s2 / n)))
        den += (len(beds) - 1) * s2
    return max(0.0, num / den) if den > 0 else 0.0


def bed_mean_variance(rho: float, sigma2: float, beds_observed: int, beds_simulated: int) -> float:
    """Bed-to-bed variance of ``mean(observed) - mean(simulated)`` [unit^2].

    ``rho sigma2 (1 / B_o + 1 / B_s)``: the recordings average the bed effects of their ``B_o`` beds,
    the simulation those of its ``B_s`` beds, independently (different beds).
    """
    return float(rho) * float(sigma2) * (1.0 / beds_observed + 1.0 / beds_simulated)


@dataclass
class BedRealisations(Realisations):
    """Bed means of a sample spread over a few beds: the bed effect as one draw shared by all components.

    The packing of a bed near its impact points shifts every output of its impacts together, so the
    bed-to-bed covariance of the component means has the low rank of the beds, as the random-field
    realisations of the trajectory level (:class:`rockpipe.diagnose.locate.Realisations`): the
    tests (:func:`~rockpipe.diagnose.locate.conditional_z`, :func:`~rockpipe.diagnose.locate.lowrank_deviance`)
    then tolerate a mismatch only along the patterns the beds make, where the diagonal term
    (:func:`bed_mean_variance`) tolerates any pattern, component by component.

    Only the variance scale differs: the recordings average the effects of their ``B_o`` beds and the
    simulation those of its ``B_s`` others, so a mean difference carries ``Sigma (1/B_o + 1/B_s)``,
    not a realisation's ``Sigma (1 + 1/R)``. ``scale`` = ``sqrt((1/B_o + 1/B_s) / (1 + 1/R))`` (R beds estimate ``Sigma``)
    multiplies :meth:`deviations` (the locate functions apply the ``(1 + 1/R) / (R - 1)`` of an ensemble);
    ``var`` holds the diagonal ``v_k (1/B_o + 1/B_s)`` of the components outside the low-rank model.
    """

    scale: float = 1.0
    #: Not an ensemble of the level's model (read by ``core`` where it treats realisations as one).
    ensemble = False

    def deviations(self, keys) -> np.ndarray:
        return super().deviations(keys) * self.scale


def bed_realisations(bed_features: list[dict], components: list[Component], beds_observed: int,
                     beds_simulated: int | None = None) -> BedRealisations:
    """:class:`BedRealisations` from the features of ``R >= 2`` beds.

    Parameters
    ----------
    bed_features : list of dict
        ``{component key: ndarray}`` of the impacts on each bed: the sample's own beds, or more beds
        of the same model to estimate the bed covariance with more degrees of freedom.
    components : list of Component
    beds_observed : int
        ``B_o``, beds the recordings are spread over (>= 1).
    beds_simulated : int, optional
        ``B_s``, beds the tested sample is spread over (default ``R``, the sample's own beds).
    """
    if len(bed_features) < 2:
        raise InputError("simulated beds", len(bed_features), "at least 2 beds")
    if beds_observed < 1:
        raise InputError("observed_beds", beds_observed, "an integer >= 1")
    rz = realisations(bed_features, components)
    n_r = len(bed_features)
    n_s = n_r if beds_simulated is None else int(beds_simulated)
    if n_s < 1:
        raise InputError("beds_simulated", beds_simulated, "an integer >= 1")
    # the locate functions scale the deviations of R beds by (1 + 1/R) / (R - 1) (a realisation's)
    factor = (1.0 / beds_observed + 1.0 / n_s) / (1.0 + 1.0 / n_r)
    return BedRealisations(rz.means, {k: v * factor for k, v in rz.var.items()}, rz.mc, scale=float(np.sqrt(factor)))


def normal_restitution(df: pd.DataFrame) -> np.ndarray:
    """``e_n = vn_out / (v_in sin alpha_in)`` [-]."""
    return df["vn_out"].to_numpy(float) / (df["v_in"].to_numpy(float) * np.sin(np.radians(df["alpha_in"])))


def mean_influence(x: np.ndarray, n_total: int) -> tuple[np.ndarray, float]:
    """Each impact's influence on its stratum's mean, ``(x_i - mean) N / n``, and the mean.

    ``x`` holds the ``n`` values of one stratum of a sample of ``N = n_total`` impacts; a NaN value
    (an impact without that output) has influence 0, and a stratum without a finite value has mean
    0. Both the directional components (:meth:`ImpactLevel._signature_scores`) and the sampling
    covariance of the component means (:meth:`ImpactLevel._mean_covariance`) are built from it
    (a stratum of one impact has influence 0: its value is its mean).

    >>> import numpy as np
    >>> infl, mean = mean_influence(np.array([1.0, 3.0, np.nan]), 6)
    >>> infl.tolist(), mean
    ([-2.0, 2.0, 0.0], 2.0)
    """
    x = np.asarray(x, float)
    finite = np.isfinite(x)
    if not finite.any():
        return np.zeros(len(x)), 0.0
    mean = float(x[finite].mean())
    return np.nan_to_num(x - mean) * (n_total / len(x)), mean


class ImpactLevel:
    """Simulator of the impact level for :class:`rockpipe.diagnose.core.Diagnosis`.

    Parameters
    ----------
    observed : DataFrame
        Recorded impacts (their incident conditions are the ones simulated).
    setup : ImpactSetup or path
        The described soil and boulder (anything with ``with_mechanism`` and ``mechanism_spec``
        when a stand-in simulator is used).
    simulator : callable, optional
        ``simulator(setup, conditions, seed=..., cache_dir=..., progress=...) -> DataFrame``;
        default :func:`rockpipe.diagnose.impact_sim.simulate_impacts` (the DEM).
    mechanisms : sequence of str, optional
        Catalogue subset (default: every key of ``IMPACT_MECHANISMS``).
    replicates : int
        Beds every simulation is spread over (``B_s``; with :attr:`impacts_per_condition` left at its
        default, each observed condition is simulated once on each of them).
    cache_dir : path, optional
        Passed to the simulator.
    grid_points : int
        Values of each mechanism's parameter simulated for the fit.
    bed_seed : int
        First bed seed of the replicates (DEM only): replicate r runs on the
        bed of seed ``bed_seed + r`` in every simulation.
    observed_beds : int, optional
        Beds (independent impact sites) the recordings are spread over; default: the number of
        distinct values of the recordings' ``bed`` column, else 1 (every recording on one bed: the
        most cautious).
    impacts_per_condition : int, optional
        Simulated impacts per observed condition, 1 to ``replicates`` (default ``replicates``: every
        condition on every bed). With ``m < replicates``, condition i runs on the ``m`` beds
        ``(i + j) mod replicates``, ``j < m``: the simulation keeps ``B_s = replicates`` beds (its bed
        term) at ``m / replicates`` of the impacts. With many recordings the bed term, not the
        simulation's sampling error, limits the tests (session 8: 576 recordings simulated once each give
        the power of 384 recordings simulated 3 times, at half the DEM cost; docs/diagnose_runs.md).
    """

    name = "impact"
    #: Derived outputs tested besides OUTPUTS: ``"slip"`` (:func:`take_off_slip`, needs omega_out and the
    #: boulder radius) and ``"a_out"`` (:func:`outgoing_angle`). Off by default: on the benchmark's 6 m beds
    #: the slip is so sharp that it exposes the bed-to-bed scatter of regenerated beds (seed 17, case 0,
    #: grain shape 2.78: with it the deviance was 82.6 on the elongation-2 beds, 181.5 on the 3 beds and
    #: 125.8 on the 4 beds, and the case became unexplained).
    derived: tuple = ()
    #: Grid-fit the leading candidate of every mechanism, not only the top 3 of the signature ranking
    #: (:meth:`rockpipe.diagnose.core.Diagnosis._to_model`): the impact mechanisms are few and far from
    #: linear in their parameter (seed 17, case 6: rolling friction 0.53 reached a share explained of 0.29
    #: from its two probes, was never modelled, and explained the recordings once grid-fitted).
    model_each_mechanism = True
    #: Smallest share explained of those extra mechanisms (read by ``core`` when it supports it); a
    #: share of 0 means the signature points away from the mismatch, which no grid fit changes.
    min_share_each = 0.1
    #: Add the bed-to-bed variance of the component means to the tests (:meth:`bed_variance`, read by
    #: ``core``): an impact depends on the packing of its bed near the impact point, so the impacts of
    #: one bed are not independent (seed 7, case 0: the variance of the 3 replicate-bed means of
    #: omega_out is 4.5 times its sampling variance on average over the strata, vn_out 2.6).
    #: Session 5 ran it in the ``"share"`` form (a share per quantity from the sample's 3 beds) and lost
    #: nearly all power (seeds 31 and 37: 1/6 and 0/6 effect cases). Session 6 (seed-31 conditions, 18
    #: baseline beds): the 3-bed share overstates the bed variance (omega_out's bed / Monte Carlo variance
    #: of a bed mean 2.05 averaged over its strata from 18 beds; 3.9-7.6 in strata of beds 0-2), and the
    #: ``"diagonal"`` form from 15 beds is calibrated on 60 null sets (z sd 0.99, ``P(|z| > 2.58)`` 0.009; no
    #: bed term 1.30, 0.047 and 9/60 sets with a false alarm; diagonal 0/60) while contact dampings
    #: 0.45-0.75 stay located (16, 4, 6 components). On by default since session 6.
    bed_scatter = True
    #: Estimate the bed share from the simulation's beds only (False, the default) or pooled with the
    #: recordings' beds (True). Under the null "the recordings are draws of the model" both means carry
    #: the model's bed scatter, as :func:`rockpipe.diagnose.locate.null_z` gives both the simulated
    #: variance; pooled, a mechanism that makes beds scatter more (a shallow layer, clumps) widens its
    #: own test. Seed 7 (development), located components of the 1.003 m layer: 14 without the bed
    #: term, 2 pooled, 13 from the simulation; 22 null recordings on fresh beds: 5, 0 and 1 false alarms.
    bed_share_from_observed = False
    #: Form of the bed term when :attr:`bed_scatter` is on (:data:`BED_MODELS`): ``"diagonal"`` (each
    #: component's own bed variance ``v_k (1/B_o + 1/B_s)``, estimated from the ``replicates +
    #: scatter_beds`` beds of the described set-up, :meth:`scatter_beds_features`), ``"share"`` (session 5:
    #: ``rho_q s_k^2 (1/B_o + 1/B_s)``, ``rho_q`` pooled over the strata of a quantity from the sample's
    #: own 3 beds) or ``"lowrank"`` (:class:`BedRealisations`: one bed draw shared by all components,
    #: tested by the conditional z of each component given the others; it hides a contact damping,
    #: whose pattern is that of a denser bed, see docs).
    bed_model = "diagonal"
    #: Add one directional component per probe of every candidate (:meth:`signature_weights`): the
    #: generalised-least-squares combination of the component means along the probe's signature, with
    #: the sampling covariance of the means and the bed covariance of the described set-up. The bed
    #: covariance is nearly rank 1 (session 7, seed-31 conditions, 18 beds: top eigenvalue 51 times a
    #: component's sampling variance, the next 5.6), so a test along a signature that projects out the
    #: bed pattern sees what the per-component tests, each charged its full bed variance, cannot: a fresh
    #: set with rolling friction 0.70 gives z 4.4 along the rolling signature, its largest single component
    #: z 2.6 (``/tmp/i7/power.py``). The weights come from simulations only (never the recordings).
    signature_tests = True
    #: Leading bed patterns (eigenvectors of the bed covariance of the component means) kept in the
    #: metric of the directional weights besides each component's own bed variance
    #: (:meth:`signature_weights`). 1 and 2 are calibrated on 40 fresh null sets (0/40 alarms, rms z
    #: 0.79-1.10 per direction); all 14 are not (rms 1.04-1.54 with the full sampling covariance).
    signature_bed_directions = 1
    #: Model the candidates when no check disagrees alone but the omnibus test of the checks of recorded
    #: quantities rejects at ``core.OMNIBUS_ROUTE_P`` (read by ``core``). Off: see docs/diagnose_runs.md,
    #: "Session 13", for what it gave post hoc.
    omnibus_routes = False
    #: Share of the diagonal in the sampling metric of the directional weights, ``(1 - rho) S + rho
    #: diag(S)`` (:meth:`signature_weights`). 1 is the diagonal alone, the default until session 13
    #: (session 7: the full ``S``, rho 0, has near-singular directions that carry bed scatter the scatter
    #: beds do not resolve). 0.3 since session 14: on 15 fresh DEM null sets (development seed 97) it
    #: held the level as the diagonal did (rms directional z 0.81 against 0.84, no set significant), and on
    #: the stored run-11 cases rho 0.5-0.2 raised the right signature's z (rolling friction 3.7 to 5.5-6.0,
    #: grain shape 3.2 to 5.3-6.6; docs/diagnose_runs.md, "Session 13").
    signature_shrinkage = 0.3
    #: Low-rank bed term: beds of the described set-up simulated once, besides the ``replicates`` beds of
    #: every simulation, to estimate the bed covariance of the component means (:meth:`scatter_beds_features`).
    #: Three beds give it 2 degrees of freedom: the standardised mean difference along a bed pattern is
    #: then t-distributed with 2 degrees of freedom (``P(|t| > 1.96)`` = 0.19), not normal. With 0, or a
    #: stand-in without beds, each sample's own beds estimate it.
    scatter_beds = 12
    #: A fit whose deviance minimum is the first or last evaluated value (the grid spans the allowed
    #: range but for 2 % at each end) does not explain (read by ``core``): the mechanism at its limit only
    #: approaches the recordings. Seed 31 (session 5): both denser boulders (x2-3, out of the catalogue)
    #: were named porosity at 0.2718, the last grid value; session 4 proposed it for the seed-23 one.
    edge_estimate_explains = False
    #: Standard errors by which a fitted mechanism's PSIS-LOO must beat the baseline's to explain (read by
    #: ``core``; 1 at the trajectory level). This level has no goodness-of-fit test (a recording set is a
    #: DEM campaign), so PSIS-LOO is its only check of a fit beyond the stratified means, which a wrong
    #: mechanism can match: a denser boulder (out of the catalogue) fitted as contact damping took the
    #: deviance from 633 to 68 and PSIS-LOO up by only 42.5 (SE 39.3; recorded run 11), and by 1.6 and 1.7
    #: SE in runs 8 and 4 (2.8 SE in run 10). The right mechanisms of runs 8-12 gained 2.9 to 17 SE. Two is
    #: the usual bar for a clear difference (Sivula, Magnusson and Vehtari 2020 treat elpd_diff / SE as
    #: normal once the difference exceeds 4). Set in session 14, first recorded on seed 71.
    loo_improvement_ses = 2.0
    #: Smallest p of the omnibus test of a fitted mechanism's checks (read by ``core``: the fit's
    #: per-quantity checks taken together, :meth:`component_correlation`) for the mechanism to explain.
    #: It stands in for the goodness-of-fit test the level cannot afford (a recording set is a DEM
    #: campaign), so it has that test's bar (``core.MIN_GOF_P``). A denser boulder (out of the catalogue)
    #: fitted as contact damping matched every stratified mean within its bar and passed the 2-SE
    #: PSIS-LOO bar in recorded run 13 (+97.0, SE 36.3), with a deviance above the right fits' (70.7
    #: against 26.8-49.2; 65-143 in runs 3-11). Set in session 15 before its recorded run. Development
    #: sets (seed-71 conditions, new recordings): dense boulders x 2.3, 2.5 and 2.7 gave p 0.048, 0.26 and
    #: 0.054 (all three already unexplained by PSIS-LOO); right fits 0.44-0.55. Post hoc, run 13's dense
    #: boulder gave 0.81: against that set the test is no help, and a heavier boulder stays a known
    #: look-alike of contact damping (its signature says so).
    fit_omnibus_p = 0.05
    #: Simulations that check a detection limit (:meth:`detection_limits`), at most, per mechanism.
    limit_checks = 2
    #: Independent bed sets on which the detection limit of a mechanism that rebuilds the beds (porosity,
    #: grain shape: :meth:`resolution` not None) is confirmed (:meth:`detection_limits`); 0 keeps the
    #: limit of the level's own beds. Its probes regenerate the level's beds from the same seeds, so the
    #: new beds resemble the old ones and their shift carries the pattern of that one set of beds, which
    #: the weights, fitted on it, then find again. Set in session 19 after recorded run 17 (seed 89): its
    #: porosity limit 0.2624 came from the design's 12 beds (expected z 6.5 at 0.2629); three independent
    #: bed sets gave 3.7, 2.5 and 1.7, case 1's own recordings 2.2, the bar 4.5, and both porosity cases
    #: drawn beyond the limit (0.2629, 0.2625) were found consistent.
    limit_bed_sets = 3
    #: A limit is checked by a simulation at it when the probe beyond it expects more than this multiple
    #: of the z needed: the linear interpolation then spans a step whose shape no simulation has seen.
    #: Set in session 16 after run 14: its soil_depth limit, 1.727 m, was interpolated between probes
    #: at 2.025 m (expected z 0) and 0.4725 m (23.5), and a 1.615 m layer drawn beyond it went unseen.
    limit_check_ratio = 2.0
    #: Fewest beds (``bed`` column) over which :meth:`resample` draws whole beds instead of single
    #: impacts. The impacts of one bed share its packing (see :attr:`bed_scatter`), so resampling them
    #: one by one treats a bed's pattern as if every impact had drawn it anew, and the bootstrap
    #: interval comes out too narrow; below this count a bed bootstrap has too few distinct resamples.
    bootstrap_min_beds = 8
    #: Evaluated values re-fitted in each bootstrap replicate (read by ``core``; its default is the 7
    #: nearest the minimum): ``"all"``, since a resample of whole beds can move the minimum past the
    #: nearest few, and re-featurising 576 impacts takes about 0.1 s.
    bootstrap_values = "all"

    def __init__(self, observed: pd.DataFrame, setup, *, simulator=None, mechanisms=None, replicates: int = 2,
                 cache_dir=None, grid_points: int = 5, progress: bool = False, bed_seed: int = 0,
                 observed_beds: int | None = None, scatter_beds: int | None = None,
                 impacts_per_condition: int | None = None):
        from .impact_sim import IMPACT_MECHANISMS, ImpactSetup, simulate_impacts
        if simulator is None or simulator is simulate_impacts:  # the DEM, also when passed explicitly
            simulator = simulate_impacts
            if isinstance(setup, (str, Path)):
                setup = ImpactSetup.from_toml(setup)
            names = list(IMPACT_MECHANISMS)
        else:
            names = list(getattr(simulator, "mechanisms", ()))
        if mechanisms is not None:
            for m in mechanisms:
                if m not in names:
                    raise InputError("mechanism", m, f"one of {names}")
            names = list(mechanisms)
        if not isinstance(replicates, int) or replicates < 1:
            raise InputError("replicates", replicates, "an integer >= 1")
        if not isinstance(bed_seed, int) or isinstance(bed_seed, bool) or bed_seed < 0:
            raise InputError("bed_seed", bed_seed, "an integer >= 0")
        self.bed_seed = bed_seed
        if impacts_per_condition is None:
            impacts_per_condition = replicates
        if (not isinstance(impacts_per_condition, (int, np.integer)) or isinstance(impacts_per_condition, bool)
                or not 1 <= impacts_per_condition <= replicates):
            raise InputError("impacts_per_condition", impacts_per_condition,
                             f"an integer from 1 to replicates ({replicates})")
        self.impacts_per_condition = int(impacts_per_condition)
        if observed_beds is not None and (not isinstance(observed_beds, (int, np.integer))
                                          or isinstance(observed_beds, bool) or observed_beds < 1):
            raise InputError("observed_beds", observed_beds, "an integer >= 1")
        self._observed_beds_arg = observed_beds
        if scatter_beds is not None:
            if not isinstance(scatter_beds, (int, np.integer)) or isinstance(scatter_beds, bool) or scatter_beds < 0:
                raise InputError("scatter_beds", scatter_beds, "an integer >= 0 (extra beds of the bed variance)")
            self.scatter_beds = int(scatter_beds)
        self.observed = read_impact_observations(observed)
        self.setup = setup
        self.simulator = simulator
        self.mechanism_names = names
        self.replicates = replicates
        self.cache_dir = cache_dir
        self.grid_points = int(grid_points)
        self.progress = progress
        cols = ["v_in", "alpha_in", "omega_in"] + (["boulder_radius"] if "boulder_radius" in self.observed else [])
        self.conditions = pd.concat([self.observed[cols]] * self.impacts_per_condition, ignore_index=True)
        self._conditions_once = self.observed[cols].reset_index(drop=True)  # fixed: the cache key ignores them
        try:
            self._per_bed = "bed_seed" in inspect.signature(simulator).parameters
        except (TypeError, ValueError):  # pragma: no cover - a callable without a signature
            self._per_bed = False
        self.has_omega = "omega_out" in self.observed
        self._radius = float(getattr(getattr(setup, "boulder", None), "radius", np.nan))
        self._bins = self._strata_edges()
        self._cache: dict = {}
        self._scatter = None        # features of the scatter beds (scatter_beds_features)
        self._scatter_parts = None  # their simulated impacts
        self._sig = None            # {name: weights} of the directional components (signature_weights)
        self._computing_sig = False # features without them while the weights are computed
        self._probe_shifts = []     # (candidate, probe, shift, its noise variance) for detection_limits
        self._signature_metric = None

    @property
    def observed(self) -> pd.DataFrame:
        """The recorded impacts.

        Setting them swaps in other outputs *of the same incident conditions* and keeps the cached
        simulations, the strata edges and the signature weights; what is derived from the recordings'
        beds is reset. Recordings of other conditions need a level of their own (the benchmark builds
        one per case: where impacts failed, the recorded conditions differ)."""
        return self._observed

    @observed.setter
    def observed(self, frame: pd.DataFrame):
        self._observed = frame
        self._obs_by_bed = None
        n = self._observed_beds_arg
        self.observed_beds = int(n) if n is not None else (int(frame[BED].nunique()) if BED in frame else 1)

    def _strata_edges(self) -> dict:
        """Stratum edges per covariate: tertiles, or one stratum per value of a set covariate.

        A covariate with at most :data:`MAX_LEVELS` distinct values (e.g. the incident angles of a
        test rig) gets one stratum per value (edges half-way between them): quantile bins would merge
        a grazing angle with a steeper one and dilute a signature that lives at one angle.
        """
        edges = {}
        for c in COVARIATES:
            if c not in self.observed:
                continue
            v = self.observed[c].to_numpy(float)
            levels = np.unique(v)
            if levels.size < 2:
                continue
            if levels.size <= MAX_LEVELS:
                e = np.concatenate([[levels[0]], 0.5 * (levels[1:] + levels[:-1]), [levels[-1]]])
            else:
                e = np.unique(np.quantile(v, np.linspace(0, 1, N_BINS + 1)))
            if len(e) >= 3:
                edges[c] = e
        return edges

    def _stratum(self, c, e, k):
        closing = "]" if k == len(e) - 2 else ")"
        return f"{c} in [{e[k]:.3g}, {e[k + 1]:.3g}{closing}"

    def describe(self) -> dict:
        d = self.setup.to_dict() if hasattr(self.setup, "to_dict") else {"setup": repr(self.setup)}
        return {"setup": d, "n_observed": len(self.observed), "replicates": self.replicates,
                "observed_beds": self.observed_beds, "impacts_per_condition": self.impacts_per_condition,
                "bed_scatter": bool(self.bed_scatter),
                "bed_model": self.bed_model if self.bed_scatter else None, "scatter_beds": int(self.scatter_beds),
                "signature_tests": bool(self.signature_tests),
                "signature_bed_directions": int(self.signature_bed_directions) if self.signature_tests else None,
                "limit_bed_sets": int(self.limit_bed_sets) if self._per_bed else None,
                "beds": ({"bed_seeds": [self.bed_seed + r for r in range(self.replicates)],
                          "point_seeds": f"seed + {REPLICATE_SEED_STEP} r"} if self._per_bed else None),
                "mechanisms": self.mechanism_names, "strata": {k: v.tolist() for k, v in self._bins.items()}}

    def candidates(self) -> list[Candidate]:
        out = []
        for name in self.mechanism_names:
            spec = self.setup.mechanism_spec(name)
            lo, hi = spec.allowed
            base = spec.baseline
            probes = []
            for far in (lo, hi):
                if abs(far - base) > 0.2 * (hi - lo):
                    probes += [base + 0.5 * (far - base), base + 0.95 * (far - base)]
            out.append(Candidate(name, "everywhere", spec.parameter, spec.units, float(base), (float(lo), float(hi)),
                                 tuple(float(p) for p in probes), spec.doc, {}))
        return out

    def resolution(self, candidate: Candidate) -> float | None:
        """Parameter step below which the DEM simulates the same beds [units of the parameter].

        Beds are generated for the porosity target rounded to
        :data:`~rockpipe.diagnose.impact_sim.POROSITY_STEP` and for the clumps' elongation rounded to
        :data:`~rockpipe.diagnose.impact_sim.ELONGATION_STEP`; the other mechanisms act on the contact
        law or freeze grains at any depth (``None``: no resolution).
        """
        from .impact_sim import ELONGATION_STEP, POROSITY_STEP
        return {"porosity": POROSITY_STEP, "grain_shape": ELONGATION_STEP}.get(candidate.mechanism)

    def grid(self, candidate: Candidate) -> np.ndarray:
        lo, hi = candidate.allowed
        pad = 0.02 * (hi - lo)
        return np.linspace(lo + pad, hi - pad, self.grid_points)

    def simulate(self, candidate: Candidate | None, value: float | None, seed: int,
                 bed_set: int = 0) -> pd.DataFrame:
        """Impacts of the level's conditions with ``candidate`` at ``value`` (None: the described set-up).

        ``seed`` sets the impact points (bed r: ``seed + REPLICATE_SEED_STEP r``). With a per-bed
        simulator the impacts spread over :attr:`replicates` beds, bed r of seed ``bed_seed + r``;
        ``bed_set`` s > 0 puts them on an independent set of beds, seeds ``bed_seed +
        LIMIT_BED_SET_STEP s + r`` (used to confirm detection limits only, :meth:`detection_limits`).
        Impacts whose status is not ``ok`` are left out. Kept in memory per argument set.
        """
        if bed_set and not self._per_bed:
            raise InputError("bed_set", bed_set, "0 (a simulator without a bed_seed argument has no bed sets)")
        key = (None if candidate is None else candidate.mechanism, None if value is None else round(float(value), 9),
               int(seed)) + ((int(bed_set),) if bed_set else ())
        if key in self._cache:
            return self._cache[key]
        setup = self.setup if candidate is None else self.setup.with_mechanism(candidate.mechanism, value)
        if self._per_bed:
            first_bed = self.bed_seed + LIMIT_BED_SET_STEP * int(bed_set)
            parts = [self.simulator(setup, self._bed_conditions(r), seed=int(seed) + REPLICATE_SEED_STEP * r,
                                    bed_seed=first_bed + r, cache_dir=self.cache_dir, progress=self.progress)
                     for r in range(self.replicates)]
            out = pd.concat([p.assign(**{BED: r}) for r, p in enumerate(parts)], ignore_index=True)
            out.attrs = {"impact_sim_parts": [p.attrs.get("impact_sim", {}) for p in parts]}
        else:
            out = self.simulator(setup, self.conditions, seed=int(seed), cache_dir=self.cache_dir,
                                 progress=self.progress)
        if "status" in out:
            out = out[out["status"] == "ok"]
        out = out.reset_index(drop=True)
        self._cache[key] = out
        return out

    def _bed_conditions(self, r: int) -> pd.DataFrame:
        """The observed conditions simulated on bed ``r`` (:attr:`impacts_per_condition`).

        Condition i runs on bed r when ``(r - i) mod replicates < impacts_per_condition``: every
        condition on every bed by default; with 1 impact per condition, bed r gets rows r::replicates,
        as the benchmark spreads its recordings over their beds.
        """
        m, n_r = self.impacts_per_condition, self.replicates
        if m >= n_r:
            return self._conditions_once
        i = np.arange(len(self._conditions_once))
        return self._conditions_once[(r - i) % n_r < m]

    def _scatter_conditions(self) -> pd.DataFrame:
        """The conditions of every scatter bed: the same on each bed.

        The bed means of the scatter beds must differ by the bed and the impact points only: beds
        simulated on different subsets of the conditions would add the subsets' differences (their
        speeds within a stratum) to the bed variance. Every condition when each runs on every bed;
        with fewer :attr:`impacts_per_condition` than :attr:`replicates`, every k-th recorded condition,
        ``k = min(replicates, max(1, round(N / SCATTER_CONDITIONS)))``: bed 0's share for 3 replicates and
        576 recordings, and never fewer than about :data:`SCATTER_CONDITIONS` when the simulations
        are spread over more beds (the bed variance is what a bed mean scatters beyond its sampling
        variance, and 48 impacts a bed would leave mostly sampling variance to subtract).
        """
        m, n_r = self.impacts_per_condition, self.replicates
        if m >= n_r:
            return self._conditions_once
        k = min(n_r, max(1, round(len(self._conditions_once) / SCATTER_CONDITIONS)))
        return self._conditions_once.iloc[::k]

    def scatter_beds_features(self) -> list[dict]:
        """Features of the described set-up on each of ``replicates + scatter_beds`` beds (simulated once).

        Bed r (bed seed ``bed_seed + r``) gets the same conditions as every other
        (:meth:`_scatter_conditions`: all recorded conditions unless :attr:`impacts_per_condition` <
        ``replicates``) at the impact points of seed ``REPLICATE_SEED_STEP r``: the first ``replicates``
        are the beds of every simulation, the others only estimate the bed covariance.
        """
        if self._scatter is None:
            self._scatter = [self.features(p) for p in self._scatter_samples()]
        return self._scatter

    def _scatter_samples(self) -> list[pd.DataFrame]:
        """The impacts of :meth:`scatter_beds_features` (simulated once, kept for the directional weights)."""
        if self._scatter_parts is None:
            n = self.replicates + int(self.scatter_beds)
            conds = self._scatter_conditions()
            parts = [self.simulator(self.setup, conds, seed=REPLICATE_SEED_STEP * r,
                                    bed_seed=self.bed_seed + r, cache_dir=self.cache_dir, progress=self.progress)
                     for r in range(n)]
            parts = [p[p["status"] == "ok"] if "status" in p else p for p in parts]
            self._scatter_parts = [p.reset_index(drop=True) for p in parts]
        return self._scatter_parts

    def bed_variance(self, sample: pd.DataFrame, components: list[Component]) -> dict | None:
        """Bed-to-bed variance of each component's ``mean(observed) - mean(sample)`` [unit^2].

        By :attr:`bed_model`, with ``B_s`` the sample's beds (column ``bed``) and ``B_o``
        :attr:`observed_beds`:

        * ``"diagonal"`` (default): ``{key: v_k (1 / B_o + 1 / B_s)}``, ``v_k`` the variance of
          component k's bed means beyond their sampling variance over the ``replicates +``
          :attr:`scatter_beds` beds of the described set-up (:meth:`scatter_beds_features`; the
          sample's own beds when there are none), the same for every sample;
        * ``"lowrank"``: the same beds as a :class:`BedRealisations` (one bed draw shared by all
          components);
        * ``"share"``: ``rho_q s_k^2 (1 / B_o + 1 / B_s)`` (:func:`bed_mean_variance`), ``s_k^2`` the
          sample's variance of component k and ``rho_q`` (:func:`between_bed_share`) pooled over the
          strata of quantity q and over the sample's beds (and the recordings' beds, when they have a
          ``bed`` column and :attr:`bed_share_from_observed` is set).

        None (no extra variance) when :attr:`bed_scatter` is off or the sample is not spread over 2
        or more beds.
        """
        if not self.bed_scatter or BED not in sample or sample[BED].nunique() < 2:
            return None
        if self.bed_model not in BED_MODELS:
            raise InputError("ImpactLevel.bed_model", self.bed_model, f"one of {BED_MODELS}")
        beds = sorted(sample[BED].unique())
        sim_by_bed = [self.features(sample[sample[BED] == b]) for b in beds]
        scatter = (self.scatter_beds_features() if self.bed_model != "share" and self.scatter_beds > 0
                   and self._per_bed else None)
        if self.bed_model in ("diagonal", "lowrank"):
            # the described set-up's bed covariance for every sample: under CRN the mechanisms act on
            # the same beds, and a candidate cannot widen its own tolerance
            rz = bed_realisations(scatter or sim_by_bed, components, self.observed_beds, beds_simulated=len(beds))
            return dict(rz.var) if self.bed_model == "diagonal" else rz
        if self._obs_by_bed is None:
            self._obs_by_bed = ([self.features(self.observed[self.observed[BED] == b])
                                 for b in sorted(self.observed[BED].unique())]
                                if BED in self.observed and self.bed_share_from_observed else [])
        whole = self.features(sample)
        out = {}
        for q in dict.fromkeys(c.quantity for c in components):
            keys = [c.key for c in components if c.quantity == q]
            groups = [[f.get(k, []) for f in by_bed] for k in keys for by_bed in (sim_by_bed, self._obs_by_bed)
                      if by_bed]
            rho = between_bed_share(groups)
            for k in keys:
                v = np.asarray(whole.get(k, []), float)
                v = v[np.isfinite(v)]
                if len(v) >= 2:
                    out[k] = bed_mean_variance(rho, float(v.var(ddof=1)), self.observed_beds, len(beds))
        return out

    def components(self, observed, baseline) -> list[Component]:
        """Every (quantity, stratum) component, plus one directional component per probe
        (:attr:`signature_tests`, :meth:`signature_weights`; mean only, no KS)."""
        comps = self._base_components()
        if self.signature_tests:
            comps += [Component(SIGNATURE, name, shape_test=False) for name in self.signature_weights()]
        return comps

    def _base_components(self) -> list[Component]:
        qs = [q for q in OUTPUTS if q != "omega_out" or self.has_omega] + list(self._derived_names())
        comps = [Component(q, "all", position=float("nan")) for q in qs]
        for c, e in self._bins.items():
            for k in range(len(e) - 1):
                mid = 0.5 * (e[k] + e[k + 1])
                comps += [Component(q, self._stratum(c, e, k), position=mid) for q in qs]
        return comps

    def features(self, sample: pd.DataFrame) -> dict:
        df = sample
        vals = {q: df[q].to_numpy(float) for q in ("vt_out", "vn_out") }
        if self.has_omega and "omega_out" in df:
            vals["omega_out"] = df["omega_out"].to_numpy(float)
        vals["e_n"] = normal_restitution(df)
        names = self._derived_names()
        if "slip" in names and "omega_out" in df:
            radius = (df["boulder_radius"].fillna(self._radius).to_numpy(float) if "boulder_radius" in df
                      else self._radius)
            vals["slip"] = take_off_slip(df, radius)
        if "a_out" in names:
            vals["a_out"] = outgoing_angle(df)
        masks = {"all": np.ones(len(df), bool)}
        for c, e in self._bins.items():
            x = df[c].to_numpy(float)
            idx = np.clip(np.searchsorted(e, x, side="right") - 1, 0, len(e) - 2)
            for k in range(len(e) - 1):
                masks[self._stratum(c, e, k)] = idx == k
        f = {(q, where): v[m] for where, m in masks.items() for q, v in vals.items()}
        if self.signature_tests and not self._computing_sig:
            f.update(self._signature_scores(vals, masks, self.signature_weights()))
        return f

    @staticmethod
    def _signature_scores(vals: dict, masks: dict, weights: dict) -> dict:
        """Per-impact values ``u`` whose mean is ``T = sum_k w_k mean_k`` (the directional statistic).

        ``u_i = T + sum_k w_k (x_i - mean_k) N / n_k`` over the components k impact i belongs to (``n_k``
        impacts of the sample in k's stratum): the influence of impact i on ``T``, which averages to 0,
        so ``var(u) / N`` is the sampling variance of ``T`` for strata of fixed size (the incident
        conditions are set), the covariances of the means (an impact is in several strata) included.
        Uncentred values would add the spread of the strata's levels, which is no sampling error.
        """
        n = len(next(iter(masks.values())))
        out = {}
        for name, w in weights.items():
            u = np.zeros(n)
            total = 0.0
            for (q, where), wk in w.items():
                m = masks.get(where)
                if q not in vals or m is None or not m.any():
                    continue
                influence, mean = mean_influence(vals[q][m], n)
                u[m] += wk * influence
                total += wk * mean
            out[(SIGNATURE, name)] = u + total
        return out

    def _mean_covariance(self, sample: pd.DataFrame, keys: list) -> np.ndarray:
        """Sampling covariance of the component means of ``sample`` (independent impacts), [unit^2].

        From the influence of each impact on each mean, ``(x_i - mean_k) N / n_k`` inside k's stratum:
        ``cov = Phi^T Phi / N^2`` (exact for the means of fixed strata).
        """
        f_vals, masks = self._values_and_masks(sample)
        n = len(sample)
        phi = np.zeros((n, len(keys)))
        for j, (q, where) in enumerate(keys):
            m = masks.get(where)
            if q not in f_vals or m is None or not m.any():
                continue
            phi[m, j] = mean_influence(f_vals[q][m], n)[0]
        return phi.T @ phi / n ** 2

    def component_correlation(self, observed: pd.DataFrame, sample: pd.DataFrame, components: list[Component],
                              realisation_var=None) -> tuple[list, np.ndarray]:
        """(keys, correlation) of the per-quantity components' mean differences under the model [-].

        The covariance of ``mean(observed) - mean(sample)`` over the components that are not
        directional: the sampling covariance of both sets of means (:meth:`_mean_covariance`: an impact
        is in the whole set and in one stratum per covariate, and vn_out and e_n are nearly one
        quantity) plus, when the tests carry a bed term (``realisation_var`` not None), the bed
        covariance of :meth:`_bed_covariance` over ``1/B_o + 1/B_s`` (else the diagonal ``realisation_var``).
        Read by the omnibus test of :class:`rockpipe.diagnose.core.Diagnosis`
        (:func:`rockpipe.diagnose.locate.omnibus_test`).
        """
        keys = [c.key for c in components if c.quantity != SIGNATURE]
        cov = self._mean_covariance(observed, keys) + self._mean_covariance(sample, keys)
        bed_cov = self._bed_covariance(sample, keys) if realisation_var is not None else None
        if bed_cov is not None:
            # the beds move the components together (nearly one pattern): with the diagonal alone the
            # omnibus test would take a bed's common shift for many independent disagreements
            cov = cov + bed_cov * (1.0 / self.observed_beds + 1.0 / sample[BED].nunique())
        elif isinstance(realisation_var, dict):
            cov = cov + np.diag([float(realisation_var.get(k, 0.0)) for k in keys])
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            corr = np.where(np.outer(sd, sd) > 0, cov / np.outer(sd, sd), 0.0)
        np.fill_diagonal(corr, 1.0)
        return keys, corr

    def _values_and_masks(self, sample: pd.DataFrame) -> tuple[dict, dict]:
        """(per-impact values of each quantity, stratum masks) of ``sample``, as :meth:`features` uses them."""
        feats = self.features(sample)
        vals = {q: v for (q, where), v in feats.items() if where == "all" and q != SIGNATURE}
        masks = {"all": np.ones(len(sample), bool)}
        for c, e in self._bins.items():
            idx = np.clip(np.searchsorted(e, sample[c].to_numpy(float), side="right") - 1, 0, len(e) - 2)
            for k in range(len(e) - 1):
                masks[self._stratum(c, e, k)] = idx == k
        return vals, masks

    def signature_weights(self) -> dict:
        """``{probe name: {component key: weight}}`` of the directional components (computed once per level).

        For probe p of a candidate, ``w = Sigma^+ s_p``: ``s_p`` the shift of the component means from a
        second baseline on the same beds (seed :data:`SIGNATURE_BASE_SEED`) to the probe (seed
        ``1000 (k + 1) + j``, the seeds of the signatures of ``Diagnosis(seed=0)``, so its simulations are
        reused), ``Sigma`` the null covariance of ``mean(observed) - mean(baseline)``: the sampling
        variances ``S (N_s / N_o + 1)`` (``S`` of the baseline's means, :meth:`_mean_covariance`; ``N_o`` the
        level's recorded conditions) plus, with
        :attr:`bed_scatter`, the bed covariance of the component means ``V (2 / B_s)`` (nominally ``B_o = B_s``)
        from the ``replicates + scatter_beds`` beds of the described set-up (cov of their bed means minus
        their mean sampling covariance), reduced to its diagonal plus its :attr:`signature_bed_directions`
        leading eigenvectors; the sampling part is diagonal too (see the code for why).
        The weights use simulations only, never the recordings; the tests charge each directional
        component its own sampling and bed variance like any other (:meth:`bed_variance`).
        """
        if self._sig is not None:
            return self._sig
        self._computing_sig = True            # base features only while the weights are computed
        try:
            self._sig = self._compute_signature_weights()
        finally:
            self._computing_sig = False
        self._scatter = None                  # recomputed with the directional components
        return self._sig

    def _compute_signature_weights(self) -> dict:
        comps = self._base_components()
        keys = [c.key for c in comps]

        base = self.simulate(None, None, 0)
        # sampling variances only (diagonal): the full sampling covariance has near-singular directions
        # (vt_out - R omega_out, the take-off slip, is sharp) that carry bed scatter 15 beds do not
        # resolve; weighted by its inverse the directional z of 40 fresh null sets had rms 1.8-4.3 and
        # 27/40 sets alarmed (session 7, /tmp/i7/variants.py fullS:1). The recordings' count is taken as
        # the level's conditions (fixed when the level is made, not per case).
        samp = self._mean_covariance(base, keys)
        rho = float(self.signature_shrinkage)
        sigma = ((1.0 - rho) * samp + rho * np.diag(np.diag(samp))) * (len(base) / len(self._conditions_once) + 1.0)
        bed_cov = self._bed_covariance(base, keys)
        if bed_cov is not None:
            # nominal B_o = B_s: the weights must not depend on the recordings (nor on their bed count,
            # which the benchmark may change while it keeps the level); any fixed direction is a valid
            # test, whose variance bed_variance gives with the actual B_o
            sigma = sigma + bed_cov * (2.0 / base[BED].nunique())
        sigma_inv = np.linalg.pinv(sigma, rcond=1e-10, hermitian=True)
        reference = self.simulate(None, None, SIGNATURE_BASE_SEED)
        ref = self._component_means(reference, keys)
        ref_cov = self._mean_covariance(reference, keys)
        weights = {}
        self._probe_shifts = []
        for k, cand in enumerate(self.candidates()):
            for j, probe in enumerate(cand.probes):
                probed = self.simulate(cand, probe, 1000 * (k + 1) + j)
                shift = np.nan_to_num(self._component_means(probed, keys) - ref)
                # kept for the detection limits: the shift and its noise. On the same beds the bed draw
                # cancels from probe - reference and the impact points do not; a mechanism that
                # regenerates the beds (a resolution) adds the bed draws of both (seed 97: without them
                # porosity 0.2686 looked detectable at z 8, where the recordings at 0.262 were not). The
                # whole sampling covariance, not its diagonal: the noise's bias tr(M^+ N) needs N's
                # off-diagonal once the metric M has one (signature_shrinkage < 1), and the nested strata
                # correlate strongly (the diagonal alone gave porosity 0.2686 expected z 0, seed-67 design)
                noise = self._mean_covariance(probed, keys) + ref_cov
                if bed_cov is not None and self.resolution(cand) is not None:
                    noise = noise + bed_cov * (2.0 / base[BED].nunique())
                self._probe_shifts.append((cand, float(probe), shift, noise))
                w = sigma_inv @ shift
                norm = float(np.sqrt(max(w @ sigma @ w, 0.0)))
                if norm > 0:
                    weights[f"{cand.mechanism} {probe:.4g}"] = {key: float(x / norm) for key, x in zip(keys, w)}
        self._signature_metric = sigma
        return weights

    def detection_limits(self, z_needed: float) -> dict | None:
        """Smallest change of each mechanism these recordings would reveal, from its probes [param units].

        For every probe of :meth:`signature_weights`, the expected z of its directional test were the
        recordings simulated at the probe (:func:`rockpipe.diagnose.locate.directional_expected_z`: the
        noise of the simulated shift taken out), divided by that test's own standard deviation with the
        recordings' count and beds: the sampling variance of its per-impact scores over the baseline and
        its bed variance (:meth:`bed_variance`), as the test charges it. The limit is where that expected
        z, interpolated from 0 at the baseline through the probes, reaches ``z_needed``
        (:func:`rockpipe.diagnose.locate.detection_limit`; see
        :func:`rockpipe.diagnose.locate.detectable_z`). It is what the design can resolve, computed from
        simulations only: a "consistent" verdict rules out changes beyond it, not smaller ones.

        A mechanism that rebuilds the beds (:meth:`resolution` not None) and reaches the bar on the
        level's beds is measured again on :attr:`limit_bed_sets` independent sets of beds: each probe's
        shift is simulated on every set against the described set-up on the same set, the shifts are
        averaged, and the expected z is that of the strongest of the mechanism's (fixed) tests
        (:meth:`_probe_on_bed_sets`). The limit reported is the one through these; the level's own probes
        and limit are kept under ``level_beds``.

        Returns ``{mechanism: {"parameter", "units", "baseline", "limit" (None: not reached within the
        probes), "probes": [{"value", "expected_z"}, ...], "z_needed"}}`` (a probe on the bed sets also
        has ``by_bed_set``, and its entry ``level_beds`` and ``bed_sets``), or None without directional
        tests.
        """
        if not self.signature_tests:
            return None
        weights = self.signature_weights()
        sigma = self._signature_metric
        test_sd = self.directional_test_sd()
        out, cand_of = {}, {}
        for cand, probe, shift, noise in self._probe_shifts:
            entry = out.setdefault(cand.mechanism, {"parameter": cand.parameter, "units": cand.units,
                                                    "baseline": cand.baseline, "probes": []})
            cand_of[cand.mechanism] = cand
            name = f"{cand.mechanism} {probe:.4g}"
            if name not in weights:
                continue
            sd = test_sd[name]
            ez = directional_expected_z(shift, noise, sigma, sd) if sd > 0 else 0.0
            entry["probes"].append({"value": round(probe, 6), "expected_z": round(float(ez), 3)})
        for mechanism, entry in out.items():
            cand = cand_of[mechanism]
            limit = self._checked_limit(cand, entry, weights, test_sd, z_needed)
            if limit is not None and self._confirmed_on_bed_sets(cand):
                # the level's beds found a limit: measure it again on independent beds (limit_bed_sets).
                # A limit they do not reach is not reported, while a mechanism the level's beds miss
                # stays missed: a case is marked resolvable only where both agree
                entry["level_beds"] = {"probes": entry["probes"], "limit": round(limit, 6)}
                entry["probes"] = [self._probe_on_bed_sets(cand, probe, seed, weights, test_sd)
                                   for probe, seed in self._probe_seeds(cand) if f"{mechanism} {probe:.4g}" in weights]
                limit = self._checked_limit(cand, entry, weights, test_sd, z_needed, bed_sets=True)
                entry["bed_sets"] = {"sets": int(self.limit_bed_sets),
                                     "bed_seeds": f"bed_seed + {LIMIT_BED_SET_STEP} s + r, s = 1-{self.limit_bed_sets}"}
            entry["limit"] = None if limit is None else round(limit, 6)
            entry["z_needed"] = round(float(z_needed), 3)
        return out

    def _confirmed_on_bed_sets(self, cand) -> bool:
        """Whether ``cand``'s detection limit is measured on independent bed sets (:attr:`limit_bed_sets`)."""
        return bool(self._per_bed and int(self.limit_bed_sets) > 0 and self.resolution(cand) is not None)

    def _probe_seeds(self, cand) -> list[tuple[float, int]]:
        """``[(probe, impact-point seed)]`` of ``cand``'s probes, as :meth:`signature_weights` simulates them."""
        k = [c.mechanism for c in self.candidates()].index(cand.mechanism)
        return [(float(p), 1000 * (k + 1) + j) for j, p in enumerate(cand.probes)]

    def _probe_on_bed_sets(self, cand, value: float, seed: int, weights: dict, test_sd: dict) -> dict:
        """A probe entry of :meth:`detection_limits` measured on the independent bed sets.

        ``expected_z`` is that of their mean shift along the strongest of ``cand``'s fixed tests;
        ``by_bed_set`` the strongest test's z on each set alone, which shows how much one set of beds
        decides.
        """
        shifts = self._bed_set_shifts(cand, value, seed)
        return {"value": round(float(value), 6),
                "expected_z": round(self._strongest_z(cand, np.mean(shifts, axis=0), weights, test_sd), 3),
                "by_bed_set": [round(self._strongest_z(cand, x, weights, test_sd), 3) for x in shifts]}

    def _bed_set_shifts(self, cand, value: float, seed: int) -> list[np.ndarray]:
        """Shift of the component means from the described set-up to ``cand`` at ``value`` on each bed set.

        Set s (1 to :attr:`limit_bed_sets`) simulates both on its own beds (``bed_set`` s of
        :meth:`simulate`), the described set-up at the points of seed ``SIGNATURE_BASE_SEED +
        LIMIT_BED_SET_STEP s`` and the mechanism at ``seed + LIMIT_BED_SET_STEP s``: the shift is the
        mechanism's on beds no weight was fitted on, with their own bed draw.
        """
        keys = [c.key for c in self._base_components()]
        out = []
        for s in range(1, int(self.limit_bed_sets) + 1):
            step = LIMIT_BED_SET_STEP * s
            ref = self._component_means(self.simulate(None, None, SIGNATURE_BASE_SEED + step, bed_set=s), keys)
            at = self._component_means(self.simulate(cand, float(value), int(seed) + step, bed_set=s), keys)
            out.append(np.nan_to_num(at - ref))
        return out

    def _strongest_z(self, cand, shift: np.ndarray, weights: dict, test_sd: dict) -> float:
        """``max |w . shift| / sd`` over ``cand``'s directional tests (weights ``w``, sds ``test_sd``) [-]."""
        keys = [c.key for c in self._base_components()]
        best = 0.0
        for name, w in weights.items():
            if name.rsplit(" ", 1)[0] == cand.mechanism and test_sd.get(name, 0.0) > 0:
                best = max(best, abs(float(np.array([w.get(key, 0.0) for key in keys]) @ shift)) / test_sd[name])
        return best

    def directional_test_sd(self) -> dict:
        """``{probe name: standard deviation}`` of each directional test's mean difference [-].

        As the test charges it with the level's recordings: the sampling variance of the per-impact
        scores over the baseline, ``var (1/N_o + 1/N_s)``, plus the test's bed variance
        (:meth:`bed_variance`).
        """
        base = self.simulate(None, None, 0)
        comps = self.components(self.observed, base)
        feats = self.features(base)
        rv = self.bed_variance(base, comps)
        bed_var = rv.var if isinstance(rv, Realisations) else (rv or {})
        n_o, n_s = max(len(self.observed), 1), len(base)
        out = {}
        for name in self.signature_weights():
            key = (SIGNATURE, name)
            u = np.asarray(feats[key], float)
            out[name] = float(np.sqrt(u.var(ddof=1) * (1.0 / n_o + 1.0 / n_s) + float(bed_var.get(key, 0.0))))
        return out

    def _checked_limit(self, cand, entry: dict, weights: dict, test_sd: dict, z_needed: float,
                       bed_sets: bool = False) -> float | None:
        """The detection limit of ``entry``'s probes, checked by simulations at it where they are far apart.

        Interpolated linearly (:func:`rockpipe.diagnose.locate.detection_limit`), a limit between a probe
        that expects little and one that expects far more than ``z_needed`` (:attr:`limit_check_ratio`)
        assumes a straight response over a step no simulation has seen; a response that rises late (a
        layer felt only once it is thin) makes such a limit optimistic. The mechanism is then simulated
        at the limit (seed ``1000 (k + 1) + 100 + i``, ``k`` the candidate's index), its expected z
        (:meth:`_expected_z_at`) joins the probes as a ``checked`` one, and the limit is interpolated
        again, up to :attr:`limit_checks` times, or until a check lands within :data:`LIMIT_CONFIRMED` of
        ``z_needed``. A check between two values that both expect some z is placed where log z
        interpolates to ``z_needed`` (it converges on a late response, where the straight line creeps);
        the limit reported stays the straight-line one through every probe and check. With ``bed_sets``
        the checks are simulated on the independent bed sets (:meth:`_probe_on_bed_sets`).
        """
        probes, base = entry["probes"], entry["baseline"]
        k = [c.mechanism for c in self.candidates()].index(cand.mechanism)
        def through_probes():
            probes.sort(key=lambda p: abs(p["value"] - base))
            return detection_limit([p["value"] for p in probes], [p["expected_z"] for p in probes], base, z_needed)

        limit = None
        for i in range(int(self.limit_checks) + 1):
            limit = through_probes()
            if limit is None or i == int(self.limit_checks):
                break
            beyond = [p for p in probes if abs(p["value"] - base) > abs(limit - base) + 1e-12]
            if not beyond or beyond[0]["expected_z"] <= self.limit_check_ratio * z_needed:
                break
            below = ([p for p in probes if abs(p["value"] - base) <= abs(limit - base) + 1e-12]
                     or [{"value": base, "expected_z": 0.0}])[-1]
            at = limit
            if 0.0 < below["expected_z"] < z_needed:
                # the bracket's ends both expect something: interpolate log z, the straight line of a
                # response that grows by a factor per step (a straight line in z stays optimistic)
                f = np.log(z_needed / below["expected_z"]) / np.log(beyond[0]["expected_z"] / below["expected_z"])
                at = below["value"] + f * (beyond[0]["value"] - below["value"])
            check_seed = 1000 * (k + 1) + 100 + i
            if bed_sets:
                probes.append({**self._probe_on_bed_sets(cand, at, check_seed, weights, test_sd), "checked": True})
                ez = probes[-1]["expected_z"]
            else:
                ez = self._expected_z_at(cand, at, check_seed, weights, test_sd)
                probes.append({"value": round(float(at), 6), "expected_z": round(ez, 3), "checked": True})
            if abs(ez / z_needed - 1.0) <= LIMIT_CONFIRMED:
                # the check lands on the bar within its own noise (about 1 in z): a further check would
                # move the limit by noise only
                limit = through_probes()
                break
        return limit

    def _expected_z_at(self, cand, value: float, seed: int, weights: dict, test_sd: dict) -> float:
        """Expected z of the strongest of ``cand``'s directional tests, were the recordings at ``value`` [-].

        The shift of the component means from the reference baseline (seed :data:`SIGNATURE_BASE_SEED`,
        as the probes) to a simulation at ``value``, weighed by each of the mechanism's fixed test
        directions and divided by that test's standard deviation: a fixed direction's weighted shift is
        unbiased by the simulation's noise, so no correction is needed (unlike a probe's own direction,
        :func:`rockpipe.diagnose.locate.directional_expected_z`).
        """
        keys = [c.key for c in self._base_components()]
        ref = self._component_means(self.simulate(None, None, SIGNATURE_BASE_SEED), keys)
        shift = np.nan_to_num(self._component_means(self.simulate(cand, float(value), seed), keys) - ref)
        return self._strongest_z(cand, shift, weights, test_sd)

    def _component_means(self, sample: pd.DataFrame, keys: list) -> np.ndarray:
        """Mean of each component ``keys`` over ``sample`` (NaN where its stratum is empty) [unit]."""
        f = self.features(sample)
        return np.array([np.nanmean(f[k]) if len(f.get(k, [])) else np.nan for k in keys])

    def _bed_covariance(self, base: pd.DataFrame, keys: list) -> np.ndarray | None:
        """Bed covariance of the means of components ``keys`` for one bed [unit^2], or None without beds.

        From the ``replicates + scatter_beds`` beds of the described set-up (:meth:`_scatter_samples`;
        the sample's own beds when there are none): the covariance of their bed means minus their mean
        sampling covariance, kept as its diagonal plus its :attr:`signature_bed_directions` leading
        eigenvectors, the part that 15 beds estimate well (session 7: top eigenvalue 51 sampling
        variances, the next 5.6). Divide by the beds averaged (``1/B_o + 1/B_s``) for a mean difference.
        """
        if not (self.bed_scatter and BED in base and base[BED].nunique() >= 2):
            return None
        parts = (self._scatter_samples() if self._per_bed and self.scatter_beds > 0
                 else [base[base[BED] == b].reset_index(drop=True) for b in sorted(base[BED].unique())])
        bed_means = np.array([self._component_means(p, keys) for p in parts])
        between = np.cov(np.nan_to_num(bed_means), rowvar=False) - np.mean(
            [self._mean_covariance(p, keys) for p in parts], axis=0)
        lam, vec = np.linalg.eigh(0.5 * (between + between.T))
        lam, vec = np.clip(lam[::-1], 0.0, None), vec[:, ::-1]
        r = int(self.signature_bed_directions)
        return np.diag(np.clip(np.diag(between), 0.0, None)) + (vec[:, :r] * lam[:r]) @ vec[:, :r].T

    def _derived_names(self) -> tuple:
        out = []
        for q in self.derived:
            if q == "slip" and not (self.has_omega and (np.isfinite(self._radius)
                                                       or "boulder_radius" in self.observed)):
                continue
            out.append(q)
        return tuple(out)

    def marginals(self, sample: pd.DataFrame) -> dict:
        out = {"vt_out [m/s]": sample["vt_out"].to_numpy(float), "vn_out [m/s]": sample["vn_out"].to_numpy(float),
               "e_n [-]": normal_restitution(sample)}
        if self.has_omega and "omega_out" in sample:
            out["omega_out [rad/s]"] = sample["omega_out"].to_numpy(float)
        return out

    def log_likelihood(self, observed: pd.DataFrame, sample: pd.DataFrame, draws: int) -> np.ndarray:
        """Joint Gaussian predictive of (vt_out, vn_out[, omega_out]) per observation [nats].

        The predictive of an observation is the bivariate (trivariate with spin) normal of the
        simulated impacts of its (alpha, v) cell, with their full covariance plus the recording
        resolution :data:`RESOLUTION` (a recording is known to that precision only), mixed with weight
        :data:`OUTLIER` with a broad normal (the pooled mean and 4 times the pooled covariance), as
        the trajectory level's KDE. Draws are bootstrap resamples of the cell's impacts (seed 0).

        The outputs are scored jointly because they are strongly dependent: a boulder leaving rolling
        has ``omega_out R ~ vt_out``. Scored as independent normals, the tangential motion counted twice
        and the slip ``vt_out - omega_out R`` not at all, so a fitted bed that corrects how the boulder
        leaves scored worse than the baseline while lowering the deviance a lot (seed 17: grain shape
        -26.6, SE 25.6, and porosity -5.7, SE 11.6; jointly +244, SE 29, and +35, SE 18, docs/diagnose_runs.md).
        """
        comps = ["vt_out", "vn_out"] + (["omega_out"] if self.has_omega and "omega_out" in sample else [])
        res2 = np.diag([RESOLUTION[c] ** 2 for c in comps])
        xs_all = sample[comps].to_numpy(float)
        xo_all = observed[comps].to_numpy(float)
        broad = _mvn_logpdf(xo_all, xs_all.mean(0), 4.0 * np.atleast_2d(np.cov(xs_all.T)) + res2)
        keys_o = self._cells(observed)
        keys_s = self._cells(sample)
        rng = np.random.default_rng(0)
        ll = np.zeros((draws, len(observed)))
        for cell in np.unique(keys_o):
            io = np.nonzero(keys_o == cell)[0]
            is_ = np.nonzero(keys_s == cell)[0]
            if len(is_) < len(comps) + 2:   # a cell the model hardly reaches: the whole sample
                is_ = np.arange(len(sample))
            xs, xo = xs_all[is_], xo_all[io]
            for d in range(draws):
                b = xs[rng.integers(0, len(xs), len(xs))]
                dens = _mvn_logpdf(xo, b.mean(0), np.atleast_2d(np.cov(b.T)) + res2)
                ll[d, io] = robust_log_density(dens, broad[io], OUTLIER)
        return ll

    def resample(self, observed: pd.DataFrame, rng) -> pd.DataFrame:
        """Bootstrap resample of recorded or simulated impacts.

        A frame spread over at least :attr:`bootstrap_min_beds` beds (its ``bed`` column) is resampled
        by bed: as many beds as it has are drawn with replacement, each with all its impacts (a cluster
        bootstrap, which keeps the bed-to-bed scatter in the resamples). Any other frame is resampled by
        row. The beds are taken in the order they first appear, so two samples simulated on the same
        beds (common random numbers) get the same beds from the same ``rng`` state.
        """
        if BED in observed:
            beds = pd.unique(observed[BED])
            if len(beds) >= self.bootstrap_min_beds:
                rows = observed.groupby(BED, sort=False).indices
                drawn = rng.integers(0, len(beds), len(beds))
                take = np.concatenate([rows[beds[k]] for k in drawn])
                return observed.iloc[take].reset_index(drop=True)
        return observed.iloc[rng.integers(0, len(observed), len(observed))].reset_index(drop=True)

    def _cells(self, df) -> np.ndarray:
        key = np.zeros(len(df), dtype=np.int64)
        for j, c in enumerate(("alpha_in", "v_in")):
            if c in self._bins:
                e = self._bins[c]
                idx = np.clip(np.searchsorted(e, df[c].to_numpy(float), side="right") - 1, 0, len(e) - 2)
                key = key * 10 + idx
        return key


def _mvn_logpdf(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``scipy.stats.multivariate_normal`` log density of the rows of ``x``, always one value per row."""
    from scipy import stats
    return np.atleast_1d(stats.multivariate_normal(mean, cov).logpdf(np.atleast_2d(x)))
