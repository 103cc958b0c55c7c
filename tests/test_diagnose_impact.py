"""Impact level of the diagnosis (rockpipe.diagnose.impact) and the clump settling rule it relies on.

Fast tests use a stand-in simulator; the clump test reuses the session's clump sample (conftest).
"""

import math

import numpy as np
import pandas as pd
import pytest

from rockpipe.diagnose.impact import REPLICATE_SEED_STEP, ImpactLevel
from rockpipe.diagnose.impact_sim import energy_gain
from rockpipe.dem.sample import CLUMP_SETTLE_SPEED_RATIO, GRAVITY, clump_integrator, clump_settle_speed
from rockpipe.dem.settings import SampleSettings
from rockpipe.errors import InputError


class _Setup:
    """Minimal set-up: one mechanism whose value scales vn_out."""

    def __init__(self, restitution=1.0):
        self.restitution = restitution

    def mechanism_spec(self, name):
        from rockpipe.diagnose.impact_sim import IMPACT_MECHANISMS
        return IMPACT_MECHANISMS["contact_damping"]

    def with_mechanism(self, name, value):
        return _Setup(value)

    def to_dict(self):
        return {"restitution": self.restitution}


class BedSimulator:
    """Stand-in DEM with beds: each bed has its own offset of vn_out; records its calls.

    ``vt_bed_gain``: the bed draw also shifts the vt_out coefficient by this multiple (one bed pattern
    across components); ``omega_noise``: sampling noise of omega_out [rad/s] (0: omega_out = vt_out / R).
    """

    mechanisms = ("contact_damping",)
    vt_bed_gain = 0.0
    omega_noise = 0.0

    def __init__(self, bed_sd=0.2):
        self.calls = []
        self.bed_sd = bed_sd

    def __call__(self, setup, conditions, *, seed=0, cache_dir=None, progress=False, bed_seed=None):
        self.calls.append({"seed": seed, "bed_seed": bed_seed, "n": len(conditions),
                           "restitution": setup.restitution})
        rng = np.random.default_rng(seed)
        bed = np.random.default_rng(1000 + (seed if bed_seed is None else bed_seed)).normal(0, self.bed_sd)
        out = conditions.copy()
        v, a = out["v_in"].to_numpy(), np.radians(out["alpha_in"].to_numpy())
        out["vn_out"] = (0.4 * setup.restitution + bed) * v * np.sin(a) + 0.1 * rng.standard_normal(len(out))
        out["vt_out"] = (0.7 + self.vt_bed_gain * bed) * v * np.cos(a) + 0.1 * rng.standard_normal(len(out))
        out["omega_out"] = out["vt_out"] / 0.3
        if self.omega_noise:
            out["omega_out"] += self.omega_noise * rng.standard_normal(len(out))
        out["status"] = "ok"
        return out


def _observed(n=40, seed=3):
    rng = np.random.default_rng(seed)
    table = pd.DataFrame({"v_in": rng.uniform(4, 12, n), "alpha_in": rng.choice([25.0, 45.0, 65.0, 85.0], n),
                          "omega_in": np.zeros(n)})
    return BedSimulator()(_Setup(), table, seed=seed, bed_seed=99).drop(columns="status")


def test_replicates_run_on_common_beds_with_their_own_points():
    sim = BedSimulator()
    level = ImpactLevel(_observed(), _Setup(), simulator=sim, replicates=3, bed_seed=5)
    cand = level.candidates()[0]
    base = level.simulate(None, None, 0)
    level.simulate(cand, 0.5, 1000)
    assert len(base) == 3 * len(level.observed)
    assert [c["bed_seed"] for c in sim.calls] == [5, 6, 7, 5, 6, 7]  # the same beds for every simulation
    assert [c["seed"] for c in sim.calls[3:]] == [1000 + REPLICATE_SEED_STEP * r for r in range(3)]
    assert level.describe()["beds"]["bed_seeds"] == [5, 6, 7]
    # cached: no new call
    level.simulate(None, None, 0)
    assert len(sim.calls) == 6


def test_stand_in_without_bed_seed_gets_one_call():
    calls = []

    def plain(setup, conditions, *, seed=0, cache_dir=None, progress=False):
        calls.append(len(conditions))
        return BedSimulator()(setup, conditions, seed=seed)

    level = ImpactLevel(_observed(), _Setup(), simulator=plain, replicates=2)
    level.simulate(None, None, 0)
    assert calls == [2 * len(level.observed)]


def test_bad_bed_seed_names_the_parameter():
    with pytest.raises(InputError, match="bed_seed"):
        ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), bed_seed=-1)


def test_set_angles_get_one_stratum_each():
    level = ImpactLevel(_observed(), _Setup(), simulator=BedSimulator())
    edges = level.describe()["strata"]["alpha_in"]
    assert edges == [25.0, 35.0, 55.0, 75.0, 85.0]  # 25, 45, 65 and 85 deg apart
    assert len(level.describe()["strata"]["v_in"]) == 4  # a continuous covariate keeps its tertiles
    where = {c.where for c in level.components(level.observed, None)}
    assert "alpha_in in [25, 35)" in where and "alpha_in in [75, 85]" in where


def test_energy_gain_flags_a_blow_up_only():
    frame = pd.DataFrame({"v_in": [8.77, 10.0, 10.0, 5.0], "omega_in": [0.0, 0.0, 20.0, 0.0],
                          "vt_out": [404.7, 6.0, 9.0, 2.0], "vn_out": [46.6, 3.0, 2.0, 5.2],
                          "omega_out": [199.2, 20.0, 30.0, 0.0]})
    # row 3: more speed than brought but within the work of gravity over one radius
    assert energy_gain(frame, 0.3).tolist() == [True, False, False, False]
    frame.loc[3, "vn_out"] = 6.0
    assert energy_gain(frame, np.full(4, 0.3))[3]


# -- the clump settling rule (rockpipe.dem.sample) -----------------------------------------------------
def test_clump_rule_lines_and_threshold():
    settings = SampleSettings(grain_shape="clump", width_ratio=20.0)
    assert clump_settle_speed(settings) == pytest.approx(CLUMP_SETTLE_SPEED_RATIO * math.sqrt(GRAVITY * 0.3))
    lines = clump_integrator("/x/input.rigid")
    assert lines.splitlines()[0].split()[:4] == ["fix", "integrate", "all", "rigid/small"]
    assert "fix             disc_speed_avg all ave/time 10 50 500 c_disc_speed_max" in lines


def test_clump_bed_stops_on_the_speed_rule(clump_sample):
    """Before the rule, the deposition of a clump bed always ran to max_settle_time (docs/dem.md)."""
    meta = clump_sample.metadata
    settings = clump_sample.settings
    max_steps = int(settings.max_settle_time / clump_sample.timestep)
    assert meta["settle_rule"] == "largest disc speed"
    assert meta["deposit_stopped"] and meta["settled"]
    assert meta["deposit_steps"] < max_steps and meta["settle_steps"] < max_steps
    bed = clump_sample.bed()
    # the rule averages over 500 steps, so a snapshot may exceed it a little
    assert np.hypot(bed["vx"], bed["vy"]).max() < 2 * meta["speed_threshold"]


# -- the porosity calibration through the diagnosis (slow: about 8 min on 2 busy cores) ---------------
@pytest.mark.slow
def test_porosity_calibration_on_four_small_beds_holds_the_hidden_porosity(engine, tmp_path):
    """Recordings on 4 beds deposited for porosity 0.26 against a set-up of porosity 0.165 (docs/diagnose.md).

    With the bed-to-bed variance of 16 described beds counted (since session 6), 200 recordings on 4
    beds of 20 R_m locate nothing (session 11: deviance 68.7 over 34 checks, none significant; the
    session-3 naming predates the bed term). Calibration mode still fits porosity: the deviance falls
    (68.7 -> 36.9) but jumps from grid value to grid value, each a new set of beds (35-77), so the
    interval, widened by that noise, must hold the hidden 0.26; it also holds the described 0.165, which
    is what 4 such beds can say.
    """
    from rockpipe.diagnose import diagnose_impact
    from rockpipe.diagnose.impact_sim import ImpactSetup, SimulationSpec, simulate_impacts

    setup = ImpactSetup(simulation=SimulationSpec(width_ratio=20.0, points=30, seed=1))
    rng = np.random.default_rng(4242)
    n, beds = 200, 4
    conds = pd.DataFrame({"v_in": rng.uniform(4.0, 12.0, n).round(2),
                          "alpha_in": rng.choice([25.0, 45.0, 65.0, 85.0], n), "omega_in": np.zeros(n)})
    truth = setup.with_mechanism("porosity", 0.26)
    obs = pd.concat([simulate_impacts(truth, conds.iloc[k::beds], seed=5000 + k, bed_seed=5000 + k,
                                      cache_dir=tmp_path / "cache", workers=1).assign(bed=k)
                     for k in range(beds)]).sort_index()
    # the bed column tells the diagnosis the recordings average 4 beds' scatter (ImpactLevel.bed_variance)
    obs = obs[obs["status"] == "ok"][["v_in", "alpha_in", "omega_in", "vt_out", "vn_out", "omega_out", "bed"]]
    r = diagnose_impact(obs, setup, tmp_path / "out", seed=0, progress=False, mechanisms=["porosity"],
                        replicates=4, cache_dir=tmp_path / "cache", calibrate=True)
    assert r.verdict in ("consistent", "missing_physics")
    c = r.calibration
    assert c["name"] == "porosity" and c["low"] <= 0.26 <= c["high"]
    assert c["chi2_fitted"] < r.fit_before["chi2"]
    assert c["smoothed"]["noise_sd"] > 0
    import json
    assert json.loads(r.report_json.read_text())["calibration"]["estimate"] == pytest.approx(c["estimate"])


def test_the_dem_passed_explicitly_keeps_the_catalogue():
    """The benchmark passes simulate_impacts itself: its five mechanisms must remain candidates."""
    from rockpipe.diagnose.impact_sim import IMPACT_MECHANISMS, ImpactSetup, simulate_impacts
    level = ImpactLevel(_observed(), ImpactSetup(), simulator=simulate_impacts)
    assert [c.mechanism for c in level.candidates()] == list(IMPACT_MECHANISMS)


def test_resolution_is_the_bed_rounding_step_of_bed_mechanisms():
    from rockpipe.diagnose.impact_sim import ELONGATION_STEP, POROSITY_STEP, ImpactSetup
    from rockpipe.diagnose.name import Candidate
    level = ImpactLevel(_observed(), ImpactSetup(), simulator=BedSimulator())

    def cand(m):
        return Candidate(m, "everywhere", "p", "-", 0.0, (0.0, 1.0), (0.5,), "", {})

    assert level.resolution(cand("porosity")) == POROSITY_STEP
    assert level.resolution(cand("grain_shape")) == ELONGATION_STEP
    assert level.resolution(cand("contact_damping")) is None and level.resolution(cand("soil_depth")) is None


def _rolling(n, seed, coupled):
    """Impacts at one angle whose spin follows vt_out (rolling) or is drawn independently with the same marginal."""
    rng = np.random.default_rng(seed)
    vt = rng.normal(3.0, 1.0, n)
    omega = vt / 0.3 + rng.normal(0, 0.3, n) if coupled else rng.permutation(vt / 0.3) + rng.normal(0, 0.3, n)
    return pd.DataFrame({"v_in": rng.uniform(4, 12, n), "alpha_in": np.full(n, 25.0), "omega_in": np.zeros(n),
                         "vt_out": vt, "vn_out": rng.normal(1.5, 0.4, n), "omega_out": omega, "status": "ok"})


def test_loo_predictive_scores_the_outputs_jointly():
    # same marginals, but only one model has the recordings' rolling (omega_out R = vt_out): scored as
    # independent normals both would get the same score
    from rockpipe.diagnose.fit import loo_compare
    obs = _rolling(120, 1, True).drop(columns="status")
    level = ImpactLevel(obs, _Setup(), simulator=BedSimulator())
    rolling, independent = _rolling(600, 2, True), _rolling(600, 3, False)
    ll_r, ll_i = level.log_likelihood(obs, rolling, 20), level.log_likelihood(obs, independent, 20)
    assert ll_r.shape == (20, len(obs)) and np.isfinite(ll_r).all()
    cmp = loo_compare(ll_i, ll_r)
    assert cmp["elpd_diff"] > 5 * cmp["dse"] > 0
    # an outlying recording costs a bounded amount (the broad part of the mixture)
    far = obs.copy()
    far.loc[0, "vt_out"] = 40.0
    assert np.isfinite(level.log_likelihood(far, rolling, 5)).all()


def test_derived_outputs_are_components_only_when_asked():
    from rockpipe.diagnose.impact import outgoing_angle, take_off_slip
    from rockpipe.diagnose.impact_sim import ImpactSetup
    obs = _observed()
    df = pd.DataFrame({"vt_out": [3.0, 0.0], "vn_out": [0.0, 2.0], "omega_out": [10.0, 0.0]})
    assert np.allclose(take_off_slip(df, 0.3), [0.0, 0.0]) and np.allclose(outgoing_angle(df), [0.0, 90.0])
    level = ImpactLevel(obs, ImpactSetup(), simulator=BedSimulator())
    level.signature_tests = False        # the stand-in cannot simulate the DEM set-up's probes
    assert not {c.quantity for c in level.components(obs, obs)} & {"slip", "a_out"}
    level.derived = ("slip", "a_out")
    f = level.features(obs)
    assert {c.quantity for c in level.components(obs, obs)} >= {"slip", "a_out"}
    # the stand-in rolls exactly (omega_out = vt_out / 0.3, the set-up's boulder radius)
    assert np.allclose(f[("slip", "all")], 0.0) and len(f[("a_out", "all")]) == len(obs)


# -- bed-to-bed variance of the component means ----------------------------------------------------
def test_between_bed_share_recovers_the_bed_variance():
    from rockpipe.diagnose.impact import between_bed_share
    rng = np.random.default_rng(5)
    # 40 strata of 3 beds x 50 impacts, bed effect variance 0.02 against impact variance 1
    with_beds = [[rng.normal(u, 1.0, 50) for u in rng.normal(0, np.sqrt(0.02), 3)] for _ in range(40)]
    without = [[rng.normal(0, 1.0, 50) for _ in range(3)] for _ in range(40)]
    assert between_bed_share(with_beds) == pytest.approx(0.02, abs=0.012)
    assert between_bed_share(without) < 0.01
    assert between_bed_share([[np.ones(5)]]) == 0.0          # one bed: nothing to estimate


def _bed_observed(k, n=120, beds=3):
    """Recordings of the stand-in's baseline on ``beds`` fresh beds (numbered in column ``bed``)."""
    rng = np.random.default_rng(k)
    table = pd.DataFrame({"v_in": rng.uniform(4, 12, n), "alpha_in": rng.choice([25.0, 45.0, 65.0, 85.0], n),
                          "omega_in": np.zeros(n)})
    parts = [BedSimulator()(_Setup(), table.iloc[b::beds], seed=7000 + 10 * k + b, bed_seed=7000 + 10 * k + b)
             .assign(bed=b) for b in range(beds)]
    return pd.concat(parts).sort_index().drop(columns="status").reset_index(drop=True)


@pytest.fixture
def bed_scatter_on(monkeypatch):
    """The bed term on (the default since session 6), whatever the class default."""
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)


def test_bed_term_is_on_by_default_in_the_diagonal_form(monkeypatch):
    level = ImpactLevel(_bed_observed(4), _Setup(), simulator=BedSimulator(), replicates=3)
    base = level.simulate(None, None, 0)
    rv = level.bed_variance(base, level.components(level.observed, base))
    assert isinstance(rv, dict) and rv[("vn_out", "all")] > 0
    assert level.describe()["bed_scatter"] is True and level.describe()["bed_model"] == "diagonal"
    monkeypatch.setattr(ImpactLevel, "bed_scatter", False)
    assert level.bed_variance(base, level.components(level.observed, base)) is None


def test_bed_variance_keeps_null_recordings_on_other_beds_consistent(bed_scatter_on):
    """The stand-in's beds shift vn_out by a bed draw: impact-independent tests raise false alarms."""
    from rockpipe.diagnose.locate import compare_components
    alarms = {"independent": 0, "with beds": 0}
    for k in range(12):
        level = ImpactLevel(_bed_observed(k), _Setup(), simulator=BedSimulator(), replicates=3)
        assert level.observed_beds == 3
        base = level.simulate(None, None, 0)
        assert sorted(base["bed"].unique()) == [0, 1, 2]
        comps = level.components(level.observed, base)
        of, bf = level.features(level.observed), level.features(base)
        rv = level.bed_variance(base, comps)
        assert rv[("vn_out", "all")] > 0
        alarms["independent"] += bool(compare_components(of, bf, comps)["significant"].any())
        alarms["with beds"] += bool(compare_components(of, bf, comps, realisation_var=rv)["significant"].any())
    assert alarms["independent"] >= 6 and alarms["with beds"] <= 1, alarms


def test_bed_variance_still_locates_a_real_shift(bed_scatter_on):
    from rockpipe.diagnose.locate import compare_components
    # the stand-in's beds scatter vn_out only: a 30 % loss of tangential speed is still located
    obs = _bed_observed(1)
    obs["vt_out"] *= 0.7
    level = ImpactLevel(obs, _Setup(), simulator=BedSimulator(), replicates=3)
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    t = compare_components(level.features(level.observed), level.features(base), comps,
                           realisation_var=level.bed_variance(base, comps))
    assert set(t[t["significant"]]["quantity"]) == {"vt_out"}


def test_bed_variance_needs_beds_and_a_valid_count():
    plain = ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), replicates=1)
    base = plain.simulate(None, None, 0)
    assert plain.observed_beds == 1                       # no bed column: every recording on one bed
    assert plain.bed_variance(base, plain.components(plain.observed, base)) is None   # one simulated bed
    with pytest.raises(InputError, match="observed_beds"):
        ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), observed_beds=0)


@pytest.mark.parametrize("pooled", [False, True])
def test_swapped_recordings_get_their_own_beds(pooled, monkeypatch, bed_scatter_on):
    """The benchmark keeps the level and swaps ``observed``: the recordings' bed terms must follow."""
    monkeypatch.setattr(ImpactLevel, "bed_model", "share")       # the share pooled with the recordings' beds
    monkeypatch.setattr(ImpactLevel, "bed_share_from_observed", pooled)
    level = ImpactLevel(_bed_observed(2), _Setup(), simulator=BedSimulator(), replicates=3)
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    first = level.bed_variance(base, comps)
    level.observed = _bed_observed(3, beds=4)
    assert level.observed_beds == 4
    fresh = ImpactLevel(_bed_observed(2), _Setup(), simulator=BedSimulator(), replicates=3)
    fresh.observed = _bed_observed(3, beds=4)          # swapped before any bed term was computed
    assert level.bed_variance(base, comps) == fresh.bed_variance(fresh.simulate(None, None, 0), comps) != first


# -- low-rank bed term: one bed draw shared by all components ----------------------------------------
@pytest.fixture
def lowrank_on(monkeypatch):
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    monkeypatch.setattr(ImpactLevel, "bed_model", "lowrank")


#: Bed sd of the stand-in's vn_out coefficient in the low-rank tests: several sampling SE of the mean of
#: e_n over all recordings (its bed pattern dominates), and small enough that the recordings' uneven share
#: of each bed in a covariate stratum (not modelled) stays below the sampling error.
LOWRANK_BED_SD = 0.02


def _even_observed(k, n=240, restitution=1.0, shift_at=None, de_n=0.0, sim=None, seed_base=8000):
    """Recordings on 3 fresh stand-in beds (``sim``, default a BedSimulator of LOWRANK_BED_SD), every set
    angle equally on every bed; optionally e_n raised by ``de_n`` at the set angle ``shift_at`` only (a
    pattern no bed makes)."""
    rng = np.random.default_rng(k)
    table = pd.DataFrame({"v_in": rng.uniform(4, 12, n), "alpha_in": np.tile([25.0, 45.0, 65.0, 85.0], n // 4),
                          "omega_in": np.zeros(n)})
    bed = (np.arange(n) // 4) % 3
    sim = BedSimulator(LOWRANK_BED_SD) if sim is None else sim
    parts = [sim(_Setup(restitution), table[bed == b], seed=seed_base + 10 * k + b, bed_seed=seed_base + 10 * k + b)
             .assign(bed=b) for b in range(3)]
    out = pd.concat(parts).sort_index().drop(columns="status").reset_index(drop=True)
    if shift_at is not None:
        at = out["alpha_in"] == shift_at
        out.loc[at, "vn_out"] += de_n * out.loc[at, "v_in"] * np.sin(np.radians(shift_at))
    return out


def _located(level):
    from rockpipe.diagnose.locate import compare_components
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    t = compare_components(level.features(level.observed), level.features(base), comps,
                           realisation_var=level.bed_variance(base, comps))
    return t[t["significant"]]


@pytest.mark.parametrize("scatter_beds", [0, 12])
def test_lowrank_bed_term_keeps_null_recordings_on_other_beds_consistent(monkeypatch, scatter_beds):
    """The stand-in's bed draw scales vn_out at every angle alike: one pattern, which the low-rank term absorbs
    (estimated from the sample's own 3 beds, or from 3 + 12 beds of the described set-up)."""
    from rockpipe.diagnose.impact import BedRealisations
    monkeypatch.setattr(ImpactLevel, "scatter_beds", scatter_beds)
    alarms = {}
    for on, model in ((False, "diagonal"), (True, "lowrank")):
        monkeypatch.setattr(ImpactLevel, "bed_scatter", on)
        monkeypatch.setattr(ImpactLevel, "bed_model", model)
        alarms[model if on else "independent"] = 0
        for k in range(12):
            level = ImpactLevel(_even_observed(k), _Setup(), simulator=BedSimulator(LOWRANK_BED_SD), replicates=3)
            if on:
                base = level.simulate(None, None, 0)
                rv = level.bed_variance(base, level.components(level.observed, base))
                assert isinstance(rv, BedRealisations) and rv.n == 3 + scatter_beds and not rv.ensemble
            alarms[model if on else "independent"] += bool(len(_located(level)))
    assert alarms["independent"] >= 6 and alarms["lowrank"] <= 1, alarms


def test_scatter_beds_are_the_described_set_up_simulated_once(lowrank_on):
    """The bed covariance comes from beds 0 .. replicates + scatter_beds - 1 of the baseline, for every sample."""
    sim = BedSimulator(LOWRANK_BED_SD)
    level = ImpactLevel(_even_observed(3), _Setup(), simulator=sim, replicates=3, bed_seed=4)
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    rv_base = level.bed_variance(base, comps)
    n_before = len(sim.calls)
    cand = level.simulate(level.candidates()[0], 0.5, 1000)
    rv_cand = level.bed_variance(cand, comps)
    scatter = [c for c in sim.calls if c["restitution"] == 1.0 and c["seed"] % REPLICATE_SEED_STEP == 0][3:]
    assert [c["bed_seed"] for c in scatter] == list(range(4, 4 + 3 + ImpactLevel.scatter_beds))
    assert len(sim.calls) == n_before + 3                  # the candidate's 3 beds only: scatter beds kept
    keys = [c.key for c in comps if c.key in rv_base.means]
    assert np.allclose(rv_base.deviations(keys), rv_cand.deviations(keys))


def test_scatter_beds_keep_enough_conditions_when_simulations_are_spread_thin():
    """Spread over 12 beds (1 impact per condition), a simulation puts 48 of 576 conditions on a bed; the
    scatter beds still get every 3rd condition (192, as with 3 beds), the same on each bed."""
    from rockpipe.diagnose.impact import SCATTER_CONDITIONS
    obs = _observed(576)
    sim = BedSimulator()
    thin = ImpactLevel(obs, _Setup(), simulator=sim, replicates=12, impacts_per_condition=1, scatter_beds=2)
    assert len(thin._bed_conditions(0)) == 48
    thin._scatter_samples()
    scatter = [c for c in sim.calls if c["seed"] % REPLICATE_SEED_STEP == 0]
    assert len(scatter) == 14 and {c["n"] for c in scatter} == {SCATTER_CONDITIONS}
    three = ImpactLevel(obs, _Setup(), simulator=sim, replicates=3, impacts_per_condition=1)
    assert three._scatter_conditions().equals(three._bed_conditions(0))     # the design of runs 8-10
    every = ImpactLevel(obs, _Setup(), simulator=sim, replicates=2)
    assert len(every._scatter_conditions()) == 576                          # each condition on every bed


def test_lowrank_bed_term_locates_a_pattern_the_beds_do_not_make(monkeypatch):
    """e_n raised at 85 deg only, by about the bed sd: within the diagonal bed tolerance, but not a bed's pattern."""
    found = {}
    for model in ("diagonal", "lowrank"):
        monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
        monkeypatch.setattr(ImpactLevel, "bed_model", model)
        hits = 0
        for k in range(6):
            level = ImpactLevel(_even_observed(20 + k, shift_at=85.0, de_n=1.5 * LOWRANK_BED_SD), _Setup(),
                                simulator=BedSimulator(LOWRANK_BED_SD), replicates=3)
            sig = _located(level)
            hits += bool(((sig["quantity"] == "e_n") & sig["where"].str.startswith("alpha_in in [75")).any())
        found[model] = hits
    assert found["lowrank"] >= 5 and found["diagonal"] <= 3, found


def test_lowrank_variance_scale_is_that_of_a_mean_over_beds():
    """Along the beds' pattern, a null mean difference over its low-rank variance is F(1, 2)-like (3 beds).

    The estimate has the 2 degrees of freedom of 3 beds, so the median of the standardised square is
    about 0.67 (median of F(1, 2)) with the right scale ``1/B_o + 1/B_s``, for 1 and 3 recorded beds;
    a scale off by 2 either way (a realisation's ``1 + 1/R`` for 3 recorded beds is 2x) gives 0.3-0.45
    or 1.2-1.7 (measured with this set-up).
    """
    from rockpipe.diagnose.impact import bed_realisations
    from rockpipe.diagnose.locate import Component
    rng = np.random.default_rng(11)
    comps = [Component("q", f"s{j}") for j in range(6)]
    keys = [c.key for c in comps]
    pattern = np.linspace(0.5, 1.5, 6)                        # the one pattern of the beds
    p = pattern / np.linalg.norm(pattern)
    n = 400

    def bed():
        u = 0.3 * rng.standard_normal()
        return {k: rng.normal(u * pattern[j], 1.0, n) for j, k in enumerate(keys)}

    for b_obs in (1, 3):
        z2 = []
        for _ in range(400):
            sim = [bed() for _ in range(3)]
            obs_beds = [bed() for _ in range(b_obs)]
            obs = {k: np.concatenate([f[k] for f in obs_beds]) for k in keys}
            rz = bed_realisations(sim, comps, b_obs)
            r = np.array([obs[k].mean() - np.concatenate([f[k] for f in sim]).mean() for k in keys])
            se2 = np.array([obs[k].var(ddof=1) / len(obs[k]) + 1.0 / (3 * n) for k in keys])
            V = rz.deviations(keys) * np.sqrt((1 + 1 / 3) / 2)   # as locate.conditional_z scales it
            z2.append((p @ r) ** 2 / (p @ (np.diag(se2) + V @ V.T) @ p))
        assert 0.47 < np.median(z2) < 1.1, (b_obs, np.median(z2))


def test_bad_bed_model_names_the_parameter(monkeypatch):
    from rockpipe.diagnose.impact import bed_realisations
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    monkeypatch.setattr(ImpactLevel, "bed_model", "full")
    level = ImpactLevel(_bed_observed(1), _Setup(), simulator=BedSimulator(), replicates=3)
    base = level.simulate(None, None, 0)
    with pytest.raises(InputError, match="bed_model"):
        level.bed_variance(base, level.components(level.observed, base))
    with pytest.raises(InputError, match="simulated beds"):
        bed_realisations([level.features(base)], level.components(level.observed, base), 3)


def test_diagnosis_with_the_lowrank_bed_term_names_a_real_damping(lowrank_on):
    """Whole diagnosis through core (DataFrame samples with a low-rank bed term): restitution 0.8 is named.

    The stand-in's beds scatter vn_out by several sampling SE; the damping lowers its coefficient by 4 bed sd.
    """
    from rockpipe.diagnose.core import Diagnosis
    obs = _even_observed(40, restitution=0.8)
    level = ImpactLevel(obs, _Setup(), simulator=BedSimulator(LOWRANK_BED_SD), replicates=3, grid_points=7)
    result, _ = Diagnosis(level, seed=0, refine=2, bootstrap=5).run(level.observed)
    assert result.verdict == "missing_physics" and result.mechanism["name"] == "contact_damping"
    assert 0.7 < result.parameters["estimate"] < 0.9


def test_the_impact_level_asks_psis_loo_for_two_standard_errors(monkeypatch, lowrank_on):
    """A fit that removes the mismatch of the stratified means but beats the baseline's PSIS-LOO by only 1.5
    standard errors does not explain at the impact level (``loo_improvement_ses`` 2): the verdict is
    unexplained and the candidate says why. With the trajectory level's bar of 1 it is named."""
    from rockpipe.diagnose import core
    from rockpipe.diagnose.core import Diagnosis
    real = core.fitmod.loo_compare

    def lukewarm(a, b, names=("baseline", "fitted")):
        out = dict(real(a, b, names))
        if a is not b:
            out["dse"] = abs(out["dse"]) or 1.0
            out["elpd_diff"] = 1.5 * out["dse"]
        return out

    monkeypatch.setattr(core.fitmod, "loo_compare", lukewarm)
    obs = _even_observed(40, restitution=0.8)
    level = ImpactLevel(obs, _Setup(), simulator=BedSimulator(LOWRANK_BED_SD), replicates=3, grid_points=7)
    assert level.loo_improvement_ses == 2.0
    strict, _ = Diagnosis(level, seed=0, refine=2, bootstrap=5).run(level.observed)
    damping = [c for c in strict.candidates if c["mechanism"] == "contact_damping"]
    assert strict.verdict == "unexplained" and damping and damping[0]["loo_improves"] is False
    monkeypatch.setattr(ImpactLevel, "loo_improvement_ses", 1.0)
    lenient, _ = Diagnosis(level, seed=0, refine=2, bootstrap=5).run(level.observed)
    assert lenient.verdict == "missing_physics" and lenient.mechanism["name"] == "contact_damping"


def test_the_impact_diagnosis_reports_the_omnibus_test_of_its_recorded_quantities():
    """``fit_before["omnibus"]``: over the per-quantity components (not the directional ones), with their
    correlation; quiet on null recordings, decisive on a damping the checks also locate (beds that
    scatter the vn_out coefficient by 0.02, a tenth of the damping's shift)."""
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.impact import SIGNATURE
    sim = BedSimulator(0.02)
    table = _observed(120).drop(columns=["vt_out", "vn_out", "omega_out"])
    null = ImpactLevel(sim(_Setup(), table, seed=3, bed_seed=99).drop(columns="status"), _Setup(), simulator=sim,
                       replicates=2)
    result, samples = Diagnosis(null, seed=0, refine=1, bootstrap=5).run(null.observed)
    omnibus = result.fit_before["omnibus"]
    n_plain = sum(c.quantity != SIGNATURE for c in samples["components"])
    assert omnibus["n_components"] == n_plain < len(samples["components"])
    assert omnibus["p"] > 0.01 and 1.0 <= omnibus["df"] < n_plain
    keys, corr = null.component_correlation(null.observed, samples["baseline"], samples["components"])
    assert len(keys) == n_plain and np.allclose(np.diag(corr), 1.0) and np.allclose(corr, corr.T)
    whole = keys.index(("vn_out", "all"))
    nested = [i for i, (q, where) in enumerate(keys) if q == "vn_out" and where != "all"]
    assert min(corr[whole, i] for i in nested) > 0.1               # a stratum's impacts are in the whole set
    damped = ImpactLevel(sim(_Setup(0.7), table, seed=3, bed_seed=99).drop(columns="status"), _Setup(),
                         simulator=sim, replicates=2)
    result, _ = Diagnosis(damped, seed=0, refine=1, bootstrap=5).run(damped.observed)
    assert result.verdict == "missing_physics" and result.fit_before["omnibus"]["p"] < 1e-6


def test_diagonal_bed_term_is_each_components_own_from_the_scatter_beds(monkeypatch):
    """``bed_model = "diagonal"``: v_k (1/B_o + 1/B_s) from the bed means of the described set-up's
    replicates + scatter beds, the same for the baseline and a candidate (it cannot widen its own test)."""
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    monkeypatch.setattr(ImpactLevel, "bed_model", "diagonal")
    sim = BedSimulator()
    level = ImpactLevel(_bed_observed(5), _Setup(), simulator=sim, replicates=3)
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    rv = level.bed_variance(base, comps)
    assert rv == level.bed_variance(level.simulate(level.candidates()[0], 0.5, 1000), comps)
    beds = level.scatter_beds_features()
    assert len(beds) == 3 + ImpactLevel.scatter_beds
    key = ("e_n", "all")
    means = [np.mean(f[key]) for f in beds]
    mc = np.mean([np.var(f[key], ddof=1) / len(f[key]) for f in beds])
    v = max(np.var(means, ddof=1) - mc, 0.0)
    assert v > 0 and rv[key] == pytest.approx(v * (1 / 3 + 1 / 3), rel=1e-9)
    # one simulated bed per sample and one recorded bed: the recordings' bed counts fully
    level.observed = _bed_observed(5).assign(bed=0)
    assert level.bed_variance(base, comps)[key] == pytest.approx(v * (1 + 1 / 3), rel=1e-9)


def test_scatter_beds_is_checked_and_set_per_level():
    """``scatter_beds`` (the cost of the bed variance) is a per-level option with a clear error."""
    level = ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), scatter_beds=3)
    assert level.scatter_beds == 3 and ImpactLevel.scatter_beds == 12
    for bad in (-1, 2.5, True):
        with pytest.raises(InputError, match="scatter_beds"):
            ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), scatter_beds=bad)


# -- directional components along the probes' signatures (session 7) -----------------------------------
class PatternSimulator(BedSimulator):
    """Stand-in whose bed draw shifts vn_out and vt_out together (one bed pattern); the mechanism lowers
    vn_out only, a pattern the beds do not make."""

    vt_bed_gain = 2.0
    omega_noise = 1.0


#: Bed sd of PatternSimulator's vn_out coefficient in these tests: the vn_out bed term is several sampling SE.
PATTERN_BED_SD = 0.05


def _pattern_observed(k, n=240, restitution=1.0):
    """Recordings on 3 fresh PatternSimulator beds (every set angle equally on every bed)."""
    return _even_observed(k, n, restitution, sim=PatternSimulator(PATTERN_BED_SD), seed_base=9000)


def test_signature_score_mean_is_the_weighted_sum_of_component_means():
    """The per-impact scores average to ``sum_k w_k mean_k`` exactly, and their variance over N is the
    sampling variance of that sum (the influence covariance of the means)."""
    from rockpipe.diagnose.impact import SIGNATURE
    level = ImpactLevel(_pattern_observed(1), _Setup(), simulator=PatternSimulator(PATTERN_BED_SD), replicates=3)
    base = level.simulate(None, None, 0)
    weights = level.signature_weights()
    assert set(weights) == {f"contact_damping {p:.4g}" for p in level.candidates()[0].probes}
    f = level.features(base)
    for name, w in weights.items():
        direct = sum(wk * np.mean(f[key]) for key, wk in w.items())
        assert np.mean(f[(SIGNATURE, name)]) == pytest.approx(direct, rel=1e-9, abs=1e-12)
        keys = list(w)
        wv = np.array([w[k] for k in keys])
        cov = level._mean_covariance(base, keys)
        assert np.var(f[(SIGNATURE, name)]) / len(base) == pytest.approx(wv @ cov @ wv, rel=1e-6)
    comps = level.components(level.observed, base)
    assert [c.where for c in comps if c.quantity == SIGNATURE] == list(weights)
    assert not any(c.shape_test for c in comps if c.quantity == SIGNATURE)


def test_signature_weights_come_from_simulations_only():
    """Swapping the recordings (the benchmark's cases) keeps the weights; no recording enters them."""
    level = ImpactLevel(_pattern_observed(2), _Setup(), simulator=PatternSimulator(PATTERN_BED_SD), replicates=3)
    first = level.signature_weights()
    level.observed = _pattern_observed(3, restitution=0.5)
    assert level.signature_weights() is first
    # another level on the same incident conditions (the simulated ones) with other recorded outputs
    other = ImpactLevel(_pattern_observed(2, restitution=0.5), _Setup(), simulator=PatternSimulator(PATTERN_BED_SD),
                        replicates=3)
    assert other.signature_weights() == first


def _pattern_located(k, restitution, signature_tests, monkeypatch):
    from rockpipe.diagnose.locate import compare_components
    monkeypatch.setattr(ImpactLevel, "signature_tests", signature_tests)
    level = ImpactLevel(_pattern_observed(k, restitution=restitution), _Setup(),
                        simulator=PatternSimulator(PATTERN_BED_SD), replicates=3)
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    t = compare_components(level.features(level.observed), level.features(base), comps,
                           realisation_var=level.bed_variance(base, comps))
    return t[t["significant"]]


def test_signature_components_keep_null_recordings_consistent(monkeypatch):
    alarms = sum(bool(len(_pattern_located(k, 1.0, True, monkeypatch))) for k in range(12))
    assert alarms <= 1, alarms


def test_signature_components_see_a_shift_the_bed_pattern_hides(monkeypatch):
    """vn_out coefficient 0.35 instead of 0.40 (1 bed sd): the per-component tests, each charged the vn_out
    bed variance, miss it (0/6 measured); along the signature, where the vt_out part of the bed pattern
    cancels, it is seen (6/6 measured; with the diagonal sampling metric and the leading bed pattern)."""
    found = {on: sum(bool(len(_pattern_located(30 + k, 0.875, on, monkeypatch))) for k in range(6))
             for on in (False, True)}
    assert found[True] >= 5 and found[False] <= 3, found


@pytest.mark.parametrize("beds", [1, 2, 6, 12])
def test_bed_term_scales_with_the_recordings_bed_count(beds, monkeypatch):
    """The recordings' mean carries ``v / B_o``, the simulation's ``v / B_s``: any recorded bed count."""
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    monkeypatch.setattr(ImpactLevel, "bed_model", "diagonal")
    level = ImpactLevel(_bed_observed(6), _Setup(), simulator=BedSimulator(), replicates=3)
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    at_three = level.bed_variance(base, comps)
    level.observed = _bed_observed(6, n=240, beds=beds)
    assert level.observed_beds == beds
    rv = level.bed_variance(base, comps)
    for key in (("vn_out", "all"), ("e_n", "alpha_in in [25, 35)")):
        v = at_three[key] / (1 / 3 + 1 / 3)
        assert v > 0 and rv[key] == pytest.approx(v * (1 / beds + 1 / 3), rel=1e-9)


# -- one simulated impact per recorded condition (session 8) ------------------------------------------
def test_one_impact_per_condition_spreads_the_conditions_over_the_common_beds():
    """``impacts_per_condition=1``: condition i runs once, on bed i mod R, for the baseline and every
    candidate alike (common beds and conditions); the scatter beds all get the same conditions: every one of
    these 90 (fewer than SCATTER_CONDITIONS were recorded)."""
    sim = BedSimulator()
    obs = _bed_observed(2, n=90)
    level = ImpactLevel(obs, _Setup(), simulator=sim, replicates=3, bed_seed=5, impacts_per_condition=1,
                        scatter_beds=2)
    base = level.simulate(None, None, 0)
    cand = level.simulate(level.candidates()[0], 0.5, 1000)
    assert len(base) == len(obs) and len(cand) == len(obs)
    assert [c["bed_seed"] for c in sim.calls] == [5, 6, 7, 5, 6, 7] and [c["n"] for c in sim.calls] == [30] * 6
    for sample in (base, cand):
        for r in range(3):
            on_bed = sample[sample["bed"] == r]
            np.testing.assert_array_equal(on_bed["v_in"].to_numpy(), obs["v_in"].to_numpy()[r::3])
    # the whole set of conditions once: stratum compositions equal the recordings'
    np.testing.assert_array_equal(np.sort(base["v_in"].to_numpy()), np.sort(obs["v_in"].to_numpy()))
    scatter = level._scatter_samples()
    assert len(scatter) == 5
    for part in scatter:
        np.testing.assert_array_equal(part["v_in"].to_numpy(), obs["v_in"].to_numpy())
    assert level.describe()["impacts_per_condition"] == 1
    # the default keeps every condition on every bed
    full = ImpactLevel(obs, _Setup(), simulator=BedSimulator(), replicates=3)
    assert full.impacts_per_condition == 3 and len(full.simulate(None, None, 0)) == 3 * len(obs)


def test_two_impacts_per_condition_use_two_consecutive_beds():
    sim = BedSimulator()
    obs = _bed_observed(3, n=60)
    level = ImpactLevel(obs, _Setup(), simulator=sim, replicates=3, impacts_per_condition=2)
    base = level.simulate(None, None, 0)
    assert len(base) == 2 * len(obs)
    counts = base.groupby("v_in").size()
    assert (counts == 2).all()
    i = np.arange(len(obs))
    for r in range(3):
        expect = obs["v_in"].to_numpy()[((r - i) % 3) < 2]
        np.testing.assert_array_equal(base[base["bed"] == r]["v_in"].to_numpy(), expect)


def test_impacts_per_condition_is_checked():
    for bad in (0, 4, 1.5, True):
        with pytest.raises(InputError, match="impacts_per_condition"):
            ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), replicates=3, impacts_per_condition=bad)


def _spread_located(k, n, per_condition, shift=0.0):
    """Located components of stand-in recordings on 3 fresh beds (vt_out scaled by ``1 - shift``)."""
    from rockpipe.diagnose.locate import compare_components
    obs = _bed_observed(k, n=n)
    obs["vt_out"] *= 1.0 - shift
    level = ImpactLevel(obs, _Setup(), simulator=BedSimulator(), replicates=3, impacts_per_condition=per_condition,
                        scatter_beds=6)
    level.signature_tests = False
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    t = compare_components(level.features(level.observed), level.features(base), comps,
                           realisation_var=level.bed_variance(base, comps))
    return t


def test_one_impact_per_condition_keeps_nulls_consistent_and_finds_a_shift(bed_scatter_on):
    """With one simulated impact per recording the bed term (B_s = 3) and the sampling term (the
    simulation's own n) stay right: null recordings on other beds raise no alarm, a 20 % loss of
    tangential speed is located, and its z is that of the recordings' and simulation's counts."""
    alarms = sum(bool(_spread_located(k, 240, 1)["significant"].any()) for k in range(10))
    assert alarms <= 1, alarms
    t1 = _spread_located(20, 600, 1, shift=0.2)
    t3 = _spread_located(20, 600, 3, shift=0.2)
    z1 = float(t1.set_index(["quantity", "where"]).loc[("vt_out", "all"), "z"])
    z3 = float(t3.set_index(["quantity", "where"]).loc[("vt_out", "all"), "z"])
    assert t1["significant"].any() and z1 < 0
    # the stand-in's vt_out has no bed scatter: z^2 ~ 1 / (1/N_o + 1/N_s), 1/(2/600) against 1/(4/1800)
    assert (z1 / z3) ** 2 == pytest.approx((1 / 600 + 1 / 1800) / (2 / 600), rel=0.15)


def test_benchmark_spreads_recordings_and_simulations_alike(tmp_path):
    """The impact benchmark's design: ``n_obs`` recordings on IMPACT_OBS_BEDS beds, every simulation one
    impact per condition on IMPACT_REPLICATES common beds, the bed variance from IMPACT_SCATTER_BEDS more."""
    from rockpipe.diagnose import benchmark as bm
    from rockpipe.diagnose.impact import SCATTER_CONDITIONS
    sim = BedSimulator()
    n_obs = 2 * bm.IMPACT_OBS_BEDS * bm.IMPACT_REPLICATES  # whole drops on every bed, recorded and simulated
    rows = bm._run_impact(2, 5, tmp_path, False, False, setup=_Setup(), simulator=sim, n_obs=n_obs)
    assert len(rows) == 2
    n_bed = n_obs // bm.IMPACT_OBS_BEDS
    recorded = [c for c in sim.calls if c["bed_seed"] >= 1_000_000]
    # two cases and the design reference (bm.design_detection), each on IMPACT_OBS_BEDS beds of its own
    assert len(recorded) == 3 * bm.IMPACT_OBS_BEDS and all(c["n"] == n_bed for c in recorded)
    assert len({c["bed_seed"] for c in recorded}) == len(recorded)
    common = [c for c in sim.calls if c["bed_seed"] < bm.IMPACT_REPLICATES]
    per_bed = n_obs * bm.IMPACT_SIM_PER_CONDITION // bm.IMPACT_REPLICATES
    # the simulations' share of the conditions, or the scatter beds' (every 3rd condition on beds 0-11 too)
    assert common and {c["n"] for c in common} == {per_bed, SCATTER_CONDITIONS}
    scatter = sorted({c["bed_seed"] for c in sim.calls if bm.IMPACT_REPLICATES <= c["bed_seed"] < 1_000_000})
    assert scatter == list(range(bm.IMPACT_REPLICATES, bm.IMPACT_REPLICATES + bm.IMPACT_SCATTER_BEDS))


def test_an_interrupted_impact_benchmark_resumes_after_its_finished_cases(tmp_path):
    """The rows of the finished cases are kept in ``cases_so_far.json``; a re-run of the same cases
    diagnoses only the rest, and a different seed starts again."""
    import json

    from rockpipe.diagnose import benchmark as bm
    first = bm._run_impact(2, 5, tmp_path, False, False, setup=_Setup(), simulator=BedSimulator(), n_obs=60)
    saved = json.loads((tmp_path / "cases_so_far.json").read_text())
    (tmp_path / "cases_so_far.json").write_text(json.dumps(saved[:1]))       # interrupted after case 0
    sim = BedSimulator()
    again = bm._run_impact(2, 5, tmp_path, False, False, setup=_Setup(), simulator=sim, n_obs=60)
    assert [r["case"] for r in again] == [0, 1]
    assert again[0] == {**saved[0], "resumed": True}             # the finished case is kept, not re-run
    assert "resumed" not in again[1]
    assert again[1]["verdict"] == first[1]["verdict"] and again[1]["chi2_before"] == first[1]["chi2_before"]
    recorded = {c["bed_seed"] for c in sim.calls if c["bed_seed"] >= 1_000_000}
    # only case 1's recordings were simulated again
    assert recorded == {again[1]["obs_seed"] + 100_000 * k for k in range(bm.IMPACT_OBS_BEDS)}, recorded
    other = bm._run_impact(1, 6, tmp_path, False, False, setup=_Setup(), simulator=BedSimulator(), n_obs=60)
    assert [r["obs_seed"] for r in other] != [saved[0]["obs_seed"]]


def test_benchmark_draws_each_magnitude_where_the_design_can_resolve_it(tmp_path):
    """The design reference (the described set-up recorded once on beds of its own) gives the limits
    before any case is drawn; a mechanism's magnitude is then drawn beyond its limit, kept in
    ``design.json`` and in the case's row, and a resumed run reuses it without recording it again."""
    import json

    from rockpipe.diagnose import benchmark as bm
    sim = BedSimulator(0.02)
    rows = bm._run_impact(2, 5, tmp_path, False, False, setup=_Setup(), simulator=sim, n_obs=96)
    design = json.loads((tmp_path / "design.json").read_text())
    limit = design["detection"]["contact_damping"]["limit"]
    assert design["obs_seed"] == bm._obs_seed(5, bm.DESIGN_CASE) and 0.1 < limit < 1.0, design
    effect = [r for r in rows if r["kind"] == "contact_damping"]
    assert effect and all(r["resolvable"] and r["design_limit"] == limit and r["value"] <= limit for r in effect)
    undrawn = bm.impact_cases(2, 5, _Setup(), ["contact_damping"])           # the same draws without limits
    assert [c["kind"] for c in undrawn] == [r["kind"] for r in rows]
    again = BedSimulator(0.02)
    bm._run_impact(2, 5, tmp_path, False, False, setup=_Setup(), simulator=again, n_obs=96)
    assert not again.calls                                                   # all resumed, design reused


def test_magnitudes_start_at_the_design_limit_and_keep_their_draws():
    """One uniform per case with or without limits: a limit inside the span moves the draw's start to it
    (the case is resolvable), one beyond the span or none leaves the draw as it was (not resolvable)."""
    from rockpipe.diagnose import benchmark as bm
    plain = bm.impact_cases(12, 3, _Setup(), ["contact_damping"])
    start, end = bm.IMPACT_DRAW_SPAN
    for limit, resolvable in ((0.3, True), (0.5, True), (0.15, False), (None, False)):
        drawn = bm.impact_cases(12, 3, _Setup(), ["contact_damping"], {"contact_damping": {"limit": limit}})
        assert [c["kind"] for c in drawn] == [c["kind"] for c in plain]
        for a, b in zip(plain, drawn):
            if a["kind"] != "contact_damping":
                assert a == b
                continue
            assert b["resolvable"] is resolvable and b["design_limit"] == limit
            if not resolvable:
                assert b["value"] == a["value"]
            else:
                # baseline 1, far end 0.1: the draw's fraction u on [0.4, 0.9] is mapped onto [limit's, 0.9]
                u = (1.0 - a["value"]) / 0.9
                frac = max(start, (1.0 - limit) / 0.9)
                assert b["value"] == pytest.approx(1.0 - 0.9 * (frac + (u - start) / (end - start) * (end - frac)))
                assert b["value"] <= limit + 1e-12


class DroppingSimulator(BedSimulator):
    """Stand-in whose recorded beds lose about a tenth of their impacts (status ``failed``), a different
    tenth for each case, as DEM runs sometimes fail."""

    def __call__(self, setup, conditions, *, seed=0, cache_dir=None, progress=False, bed_seed=None):
        out = super().__call__(setup, conditions, seed=seed, cache_dir=cache_dir, progress=progress,
                               bed_seed=bed_seed)
        if bed_seed is not None and bed_seed >= 1_000_000:
            failed = np.random.default_rng(bed_seed + 7).random(len(out)) < 0.1
            out.loc[failed, "status"] = "failed"
        return out


def test_a_benchmark_case_is_diagnosed_as_it_would_be_alone(tmp_path):
    """Each case gets a level built from its own recordings: a case diagnosed after another equals the
    same case diagnosed first (here: resumed after case 0), although their recorded impacts differ."""
    import json

    from rockpipe.diagnose import benchmark as bm
    sim = DroppingSimulator()
    first = bm._run_impact(2, 5, tmp_path, False, False, setup=_Setup(), simulator=sim, n_obs=90)
    assert first[0]["n_observed"] != first[1]["n_observed"]    # the cases' recordings differ
    saved = json.loads((tmp_path / "cases_so_far.json").read_text())
    (tmp_path / "cases_so_far.json").write_text(json.dumps(saved[:1]))
    alone = bm._run_impact(2, 5, tmp_path, False, False, setup=_Setup(), simulator=DroppingSimulator(), n_obs=90)
    drop = ("seconds", "resumed", "obs_bed_porosity")  # the last: NaN for a stand-in
    assert {k: v for k, v in alone[1].items() if k not in drop} == {k: v for k, v in first[1].items()
                                                                     if k not in drop}


# -- calibration mode: the one mechanism fitted whatever the verdict ----------------------------------
def test_calibration_gives_an_interval_when_nothing_disagrees():
    """A restitution of 0.97 hides in the stand-in's bed scatter (consistent), yet calibration fits it:
    the interval holds the truth, and the summary carries it."""
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.report import summary_text
    level = ImpactLevel(_even_observed(40, n=120, restitution=0.97, sim=BedSimulator()), _Setup(),
                        simulator=BedSimulator(), replicates=3, grid_points=5)
    result, _ = Diagnosis(level, seed=0, refine=1, bootstrap=5, calibrate=True).run(level.observed)
    plain, _ = Diagnosis(level, seed=0, refine=1, bootstrap=5).run(level.observed)
    assert result.verdict == plain.verdict == "consistent" and plain.calibration is None
    c = result.calibration
    assert c["mechanism"] == "contact_damping" and c["name"] == "restitution"
    assert c["low"] <= 0.97 <= c["high"] and c["low"] < c["estimate"] < c["high"]
    assert len(c["grid"]["values"]) >= 5 and np.isfinite(c["loo"]["elpd_diff"])
    assert "Calibrated restitution" in summary_text(result)


def test_calibration_of_a_named_mechanism_is_its_fit():
    """Where the mechanism is named, the calibration is its estimate and interval, not a second fit."""
    from rockpipe.diagnose.core import Diagnosis
    obs = _even_observed(40, restitution=0.8)
    level = ImpactLevel(obs, _Setup(), simulator=BedSimulator(LOWRANK_BED_SD), replicates=3, grid_points=7)
    result, _ = Diagnosis(level, seed=0, refine=2, bootstrap=5, calibrate=True).run(level.observed)
    assert result.verdict == "missing_physics"
    c, p = result.calibration, result.parameters
    # the same fit: its estimate, and an interval that holds the named one's (the deviance profile added)
    assert c["estimate"] == p["estimate"] and c["low"] <= p["low"] and c["high"] >= p["high"]


def test_calibration_needs_exactly_one_candidate():
    from rockpipe.diagnose.core import Diagnosis

    class TwoMechanisms(BedSimulator):
        mechanisms = ("contact_damping", "rolling_resistance")

    level = ImpactLevel(_observed(), _Setup(), simulator=TwoMechanisms(), replicates=3)
    with pytest.raises(InputError, match="calibrate.*exactly one candidate"):
        Diagnosis(level, calibrate=True)
    with pytest.raises(InputError, match="calibrate"):
        Diagnosis(ImpactLevel(_observed(), _Setup(), simulator=BedSimulator()), calibrate="yes")


# -- detection limits (session 13) --------------------------------------------------------------------------
def _directional_z(level, name):
    from rockpipe.diagnose.impact import SIGNATURE
    from rockpipe.diagnose.locate import compare_components
    base = level.simulate(None, None, 0)
    comps = level.components(level.observed, base)
    t = compare_components(level.features(level.observed), level.features(base), comps,
                           realisation_var=level.bed_variance(base, comps))
    return float(t[(t["quantity"] == SIGNATURE) & (t["where"] == name)]["z"].iloc[0])


@pytest.mark.parametrize("rho", [1.0, 0.3])
def test_recordings_at_the_detection_limit_give_the_z_it_needs(monkeypatch, rho):
    """The oracle: recordings simulated at the reported limit (fresh beds) move the directional test of the
    nearest probe by ``z_needed`` on average, and recordings at the baseline by about 0 (the stand-in's
    damping scales the vn_out coefficient, so the expected z is linear in it). With the diagonal metric
    (rho 1) and with a shrunk one, whose noise bias needs the probes' whole sampling covariance."""
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    monkeypatch.setattr(ImpactLevel, "signature_shrinkage", rho)
    sim = PatternSimulator(PATTERN_BED_SD)
    level = ImpactLevel(_pattern_observed(1), _Setup(), simulator=sim, replicates=3)
    limits = level.detection_limits(4.0)
    entry = limits["contact_damping"]
    limit = entry["limit"]
    assert entry["z_needed"] == 4.0 and 0.55 < limit < 1.0, entry
    near = min((p for p in entry["probes"] if not p.get("checked")), key=lambda p: abs(p["value"] - 1.0))
    assert near["expected_z"] > 4.0
    name = f"contact_damping {near['value']:.4g}"
    at_limit, at_base = [], []
    for k in range(8):
        level.observed = _even_observed(40 + k, restitution=limit, sim=sim, seed_base=9000)
        at_limit.append(_directional_z(level, name))
        level.observed = _even_observed(60 + k, restitution=1.0, sim=sim, seed_base=9000)
        at_base.append(_directional_z(level, name))
    assert abs(np.mean(np.abs(at_limit)) - 4.0) < 1.2, at_limit
    assert abs(np.mean(at_base)) < 1.0, at_base


def test_probe_noise_is_the_whole_sampling_covariance_of_probe_and_reference():
    """The noise the detection limit takes out of a probe's simulated shift is the sampling covariance of
    the probe's and the reference's component means, off-diagonal included: the strata nest and omega_out
    follows vt_out, so the components correlate, and under a shrunk metric the noise's bias tr(M^+ N)
    depends on it (the diagonal alone gave porosity 0.2686 an expected z of 0 on the DEM)."""
    from rockpipe.diagnose.impact import SIGNATURE_BASE_SEED
    level = ImpactLevel(_pattern_observed(1), _Setup(), simulator=PatternSimulator(PATTERN_BED_SD), replicates=3)
    level.signature_weights()
    keys = [c.key for c in level._base_components()]
    reference = level.simulate(None, None, SIGNATURE_BASE_SEED)
    for j, (cand, probe, _, noise) in enumerate(level._probe_shifts):
        probed = level.simulate(cand, probe, 1000 + j)
        whole = level._mean_covariance(probed, keys) + level._mean_covariance(reference, keys)
        np.testing.assert_allclose(noise, whole, rtol=1e-12, atol=1e-15)
        corr = noise / np.sqrt(np.outer(np.diag(noise), np.diag(noise)))
        assert np.max(np.abs(corr - np.eye(len(keys)))) > 0.5


def test_more_recordings_resolve_a_smaller_change(monkeypatch):
    """The limit comes from the recordings' count and beds: four times the recordings move it toward the
    baseline; the recordings' values do not enter it (simulations only). Without the checks of the limit:
    the stand-in's response is straight, and a check adds its simulation's noise (about 1 in z)."""
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    monkeypatch.setattr(ImpactLevel, "limit_checks", 0)
    sim = PatternSimulator(PATTERN_BED_SD)
    few = ImpactLevel(_even_observed(5, n=120, sim=sim), _Setup(), simulator=sim, replicates=3)
    many = ImpactLevel(_even_observed(5, n=480, sim=sim), _Setup(), simulator=sim, replicates=3)
    lim_few = few.detection_limits(4.0)["contact_damping"]["limit"]
    lim_many = many.detection_limits(4.0)["contact_damping"]["limit"]
    assert 1.0 - lim_many < 0.8 * (1.0 - lim_few), (lim_few, lim_many)
    same = ImpactLevel(_even_observed(5, n=120, restitution=0.5, sim=sim), _Setup(), simulator=sim, replicates=3)
    assert same.detection_limits(4.0) == few.detection_limits(4.0)


def test_the_diagnosis_reports_what_the_recordings_can_resolve():
    """``fit_before["detection"]`` at the impact level, with the BH bar of its own checks; a consistent
    verdict's summary says how small a change would have gone unseen."""
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.locate import detectable_z
    from rockpipe.diagnose.report import summary_text
    sim = BedSimulator(0.02)
    table = _observed(120).drop(columns=["vt_out", "vn_out", "omega_out"])
    level = ImpactLevel(sim(_Setup(), table, seed=3, bed_seed=99).drop(columns="status"), _Setup(), simulator=sim,
                        replicates=2)
    result, _ = Diagnosis(level, seed=0, refine=1, bootstrap=5).run(level.observed)
    d = result.fit_before["detection"]["contact_damping"]
    assert d["z_needed"] == pytest.approx(detectable_z(result.fit_before["n_components"]), abs=1e-3)
    assert d["baseline"] == 1.0 and d["limit"] is not None and 0.1 < d["limit"] < 1.0
    assert result.verdict == "consistent" and "contact_damping below" in summary_text(result)


def test_an_omnibus_rejection_sends_the_diagnosis_to_the_candidates(monkeypatch, tmp_path):
    """With ``omnibus_routes`` a level whose checks lean together, none past its bar, gets its candidates
    modelled, and the damping is named only because its fit explains; without it the verdict stays
    consistent. (The route's bar is raised here: in the one-quantity stand-in the checks themselves are
    the stronger test, so a rejection at 0.01 without a significant check does not occur.)"""
    from rockpipe.diagnose import core
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.report import summary_text
    monkeypatch.setattr(ImpactLevel, "signature_tests", False)
    sim = BedSimulator(0.005)
    level = ImpactLevel(_even_observed(1, n=240, restitution=0.965, sim=sim), _Setup(), simulator=sim, replicates=3)
    plain, _ = Diagnosis(level, seed=0, refine=1, bootstrap=5).run(level.observed)
    p = plain.fit_before["omnibus"]["p"]
    assert plain.verdict == "consistent" and plain.fit_before["n_significant"] == 0 and 0.01 < p < 0.2, p
    monkeypatch.setattr(ImpactLevel, "omnibus_routes", True)
    same, _ = Diagnosis(level, seed=0, refine=1, bootstrap=5).run(level.observed)
    assert same.verdict == "consistent" and "routed" not in same.fit_before["omnibus"]   # p above the bar
    monkeypatch.setattr(core, "OMNIBUS_ROUTE_P", 0.5)
    routed, samples = Diagnosis(level, seed=0, refine=1, bootstrap=5).run(level.observed)
    assert routed.fit_before["omnibus"]["routed"] and routed.mismatch == []
    assert routed.verdict == "missing_physics" and routed.mechanism["name"] == "contact_damping"
    assert routed.parameters["low"] <= 0.965 <= routed.parameters["high"] and routed.fit_after["improved"]
    assert "disagree together" in summary_text(routed)
    from rockpipe.diagnose.report import write_report
    write_report(routed, samples, level, tmp_path)
    assert "disagree together" in (tmp_path / "report.html").read_text()


# -- the bootstrap of the fitted parameter's interval ----------------------------------------------
def _beds_frame(beds, per_bed=5):
    return pd.DataFrame({"bed": np.repeat(np.arange(beds), per_bed), "vn_out": np.arange(beds * per_bed, dtype=float)})


def test_resample_draws_whole_beds_from_frames_with_enough_beds():
    level = ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), replicates=1)
    many = _beds_frame(level.bootstrap_min_beds + 2)
    drawn = level.resample(many, np.random.default_rng(4))
    counts = drawn.groupby("bed").size()
    assert len(drawn) == len(many) and (counts % 5 == 0).all()     # every bed drawn whole, 0, 1, 2... times
    assert counts.nunique() > 1                                      # with replacement
    for b, part in drawn.groupby("bed"):                             # with all its impacts
        assert sorted(set(part["vn_out"])) == sorted(many.loc[many["bed"] == b, "vn_out"])
    # the same beds from the same state for another sample on the same beds (common random numbers)
    other = many.assign(vn_out=-many["vn_out"])
    assert (level.resample(other, np.random.default_rng(4))["bed"].to_numpy() == drawn["bed"].to_numpy()).all()


def test_resample_draws_impacts_from_frames_with_few_beds_or_none():
    level = ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), replicates=1)
    few = _beds_frame(level.bootstrap_min_beds - 1)
    counts = level.resample(few, np.random.default_rng(4)).groupby("vn_out").size()
    assert counts.max() > 1 and len(counts) < len(few)                # rows with replacement
    plain = few.drop(columns="bed")
    assert len(level.resample(plain, np.random.default_rng(4))) == len(plain)


def test_bed_bootstrap_interval_holds_a_value_the_impact_bootstrap_misses():
    """Recordings on 12 beds whose packing shifts vn_out: the impact-by-impact bootstrap treats the beds'
    shared shift as if every impact had drawn it anew, and its interval is too narrow."""
    from rockpipe.diagnose.core import Diagnosis
    truth, beds, n = 0.7, 12, 240
    rng = np.random.default_rng(505)
    table = pd.DataFrame({"v_in": rng.uniform(4, 12, n), "alpha_in": rng.choice([25.0, 45.0, 65.0, 85.0], n),
                          "omega_in": np.zeros(n)})
    obs = pd.concat([BedSimulator(0.1)(_Setup(truth), table.iloc[b::beds], seed=9000 + b, bed_seed=9000 + b)
                     .assign(bed=b) for b in range(beds)]).sort_index().drop(columns="status")
    level = ImpactLevel(obs, _Setup(), simulator=BedSimulator(0.1), replicates=beds, grid_points=7)
    diagnosis = Diagnosis(level, seed=1, bootstrap=60, refine=2)
    checks = diagnosis._checks(obs)
    cand = level.candidates()[0]
    fit = diagnosis._grid_fit(cand, [cand], checks["observed_features"], checks["components"])
    by_bed = diagnosis._bootstrap_interval(obs, fit, checks["components"], cand.allowed)
    level.bootstrap_min_beds = beds + 1
    by_impact = diagnosis._bootstrap_interval(obs, fit, checks["components"], cand.allowed)
    assert not by_impact["low"] <= truth <= by_impact["high"]
    assert by_bed["low"] <= truth <= by_bed["high"]
    assert by_bed["high"] - by_bed["low"] > 2 * (by_impact["high"] - by_impact["low"])
    # every evaluated value is re-fitted (``bootstrap_values = "all"``), not only the 7 nearest the minimum
    assert len(fit.values) > 7 and f"over the {len(fit.values)} evaluated values" in by_bed["interval"]
    level.bootstrap_values = 7
    assert "over the 7 evaluated values" in diagnosis._bootstrap_interval(obs, fit, checks["components"],
                                                                         cand.allowed)["interval"]


def _damped_with_slower_vt(loss):
    """Recordings of restitution 0.7 whose vt_out (and omega_out with it) is ``loss`` lower: a change no
    catalogue mechanism of the stand-in makes."""
    sim = BedSimulator(0.02)
    table = _observed(240).drop(columns=["vt_out", "vn_out", "omega_out"])
    obs = sim(_Setup(0.7), table, seed=3, bed_seed=99).drop(columns="status")
    obs["vt_out"] *= 1.0 - loss
    obs["omega_out"] = obs["vt_out"] / 0.3
    return ImpactLevel(obs, _Setup(), simulator=sim, replicates=2)


def test_a_fit_whose_checks_lean_together_does_not_explain(monkeypatch):
    """The omnibus test of the fitted checks (``fit_omnibus_p``): a 13 % loss of vt_out beside the damping
    leaves no check significant after the damping fit, and PSIS-LOO gains, but the vt_out and omega_out
    checks all lean one way; without the rule the damping would be named."""
    from rockpipe.diagnose.core import Diagnosis
    level = _damped_with_slower_vt(0.13)
    result, _ = Diagnosis(level, seed=0, refine=2, bootstrap=5).run(level.observed)
    damping = [c for c in result.candidates if c["mechanism"] == "contact_damping"][0]
    assert damping["n_significant_after"] == 0 and damping["loo_improves"]
    assert damping["omnibus_after"]["p"] < level.fit_omnibus_p and damping["omnibus_rule"] is False
    assert result.verdict == "unexplained"
    from rockpipe.diagnose.report import summary_text
    assert "contact_damping" in summary_text(result) and "lean together (omnibus p" in summary_text(result)
    monkeypatch.setattr(ImpactLevel, "fit_omnibus_p", None)
    lenient, _ = Diagnosis(level, seed=0, refine=2, bootstrap=5).run(level.observed)
    assert lenient.verdict == "missing_physics" and lenient.mechanism["name"] == "contact_damping"
    assert "omnibus_after" not in lenient.candidates[0]


def test_a_right_fit_passes_the_omnibus_test_of_its_checks():
    from rockpipe.diagnose.core import Diagnosis
    level = _damped_with_slower_vt(0.0)
    result, _ = Diagnosis(level, seed=0, refine=2, bootstrap=5).run(level.observed)
    assert result.verdict == "missing_physics" and result.mechanism["name"] == "contact_damping"
    damping = [c for c in result.candidates if c["mechanism"] == "contact_damping"][0]
    assert damping["omnibus_after"]["p"] > 0.5 and damping["omnibus_rule"] is True


def test_every_quantity_the_impact_level_checks_has_its_units():
    """``locate.QUANTITY_UNITS`` (the ``units`` of a report's mismatch entries) names every output, the
    derived slip and the directional tests."""
    from rockpipe.diagnose.impact import OUTPUTS, SIGNATURE
    from rockpipe.diagnose.locate import QUANTITY_UNITS
    level = ImpactLevel(_observed(), _Setup(), simulator=BedSimulator(), replicates=1)
    checked = {c.quantity for c in level.components(level.observed, level.simulate(None, None, 0))}
    assert {"vn_out", SIGNATURE} <= checked
    assert checked | set(OUTPUTS) | {"slip"} <= set(QUANTITY_UNITS)
    assert QUANTITY_UNITS["vn_out"] == "m/s" and QUANTITY_UNITS["omega_out"] == "rad/s"


class LateSimulator(PatternSimulator):
    """A PatternSimulator whose damping acts late: the vn_out coefficient barely moves down to restitution
    0.55 and falls steeply after it (as a soil layer is felt only once it is thin): 1 - 0.9 x^8, x the
    way from 1 to 0.145."""

    def __call__(self, setup, conditions, *, seed=0, cache_dir=None, progress=False, bed_seed=None):
        late = 1.0 - 0.9 * ((1.0 - setup.restitution) / 0.855) ** 8
        return super().__call__(_Setup(late), conditions, seed=seed, bed_seed=bed_seed)


def test_a_limit_interpolated_across_a_wide_step_is_checked_by_a_simulation_at_it(monkeypatch):
    """The probes of a late response (z about 1 at restitution 0.55, far above the bar at 0.145) put a
    straight-line limit where the response is still low; the checks simulate there and move the limit to
    where the expected z reaches the bar, and the probes list the checks."""
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    sim = LateSimulator(PATTERN_BED_SD)
    level = ImpactLevel(_pattern_observed(1), _Setup(), simulator=sim, replicates=3)
    monkeypatch.setattr(ImpactLevel, "limit_checks", 0)
    plain = level.detection_limits(4.0)["contact_damping"]
    monkeypatch.setattr(ImpactLevel, "limit_checks", 2)
    checked = level.detection_limits(4.0)["contact_damping"]
    far = max(plain["probes"], key=lambda p: abs(p["value"] - 1.0))
    assert far["expected_z"] > ImpactLevel.limit_check_ratio * 4.0 and not any(p.get("checked") for p in plain["probes"])
    checks = [p for p in checked["probes"] if p.get("checked")]
    assert 1 <= len(checks) <= 2 and all(far["value"] < c["value"] <= plain["limit"] + 1e-9 for c in checks), checked
    assert checked["limit"] < plain["limit"] - 0.05               # the limit moves away from the baseline
    # the oracle: a fresh simulation's strongest directional test expects far less than the bar at the
    # straight-line limit, and about the bar at the checked one
    weights, sd = level.signature_weights(), level.directional_test_sd()
    cand = level.candidates()[0]
    assert level._expected_z_at(cand, plain["limit"], 4242, weights, sd) < 0.5 * 4.0
    z_at = level._expected_z_at(cand, checked["limit"], 4242, weights, sd)
    assert 0.6 * 4.0 < z_at < 1.6 * 4.0, (z_at, checked)


class _PorositySetup:
    """Minimal set-up whose one mechanism is porosity (a mechanism that rebuilds the beds)."""

    def __init__(self, porosity=None):
        from rockpipe.diagnose.impact_sim import IMPACT_MECHANISMS
        self.spec = IMPACT_MECHANISMS["porosity"]
        self.porosity = self.spec.baseline if porosity is None else porosity

    def mechanism_spec(self, name):
        return self.spec

    def with_mechanism(self, name, value):
        return _PorositySetup(value)


class RebuiltBedSimulator(PatternSimulator):
    """A PatternSimulator whose porosity lowers the vn_out coefficient (as damping does) by ``gain`` times
    0.6 of the way to the allowed end; the gain is ``level_gain`` on the level's beds and scatter beds
    (seeds below LIMIT_BED_SET_STEP) and ``true_gain`` on any other bed: with ``true_gain`` 0 the effect
    is a pattern of the level's beds alone, as run 17's porosity limit was."""

    mechanisms = ("porosity",)

    def __init__(self, bed_sd, true_gain, level_gain=1.0):
        super().__init__(bed_sd)
        self.true_gain, self.level_gain = true_gain, level_gain

    def __call__(self, setup, conditions, *, seed=0, cache_dir=None, progress=False, bed_seed=None):
        from rockpipe.diagnose.impact import LIMIT_BED_SET_STEP
        lo, hi = setup.spec.allowed
        x = (setup.porosity - setup.spec.baseline) / (hi - setup.spec.baseline)
        gain = self.level_gain if bed_seed is not None and bed_seed < LIMIT_BED_SET_STEP else self.true_gain
        return super().__call__(_Setup(1.0 - 0.6 * gain * x), conditions, seed=seed, bed_seed=bed_seed)


def _rebuilt_level(true_gain):
    sim = RebuiltBedSimulator(PATTERN_BED_SD, true_gain)
    obs = _even_observed(1, 240, sim=PatternSimulator(PATTERN_BED_SD), seed_base=9000)
    return ImpactLevel(obs, _PorositySetup(), simulator=sim, replicates=3), sim


def test_a_limit_of_a_mechanism_that_rebuilds_the_beds_is_confirmed_on_independent_beds(monkeypatch):
    """A porosity whose effect is a pattern of the level's own beds (none on other beds) reaches the bar
    there but not on the independent bed sets: no limit is reported, the level's beds' one is kept under
    ``level_beds``, and every probe lists its z on each set. The sets' beds are new seeds, far from the
    level's, its scatter beds and the benchmark's recording beds."""
    from rockpipe.diagnose.impact import LIMIT_BED_SET_STEP
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    level, sim = _rebuilt_level(true_gain=0.0)
    entry = level.detection_limits(4.0)["porosity"]
    assert entry["level_beds"]["limit"] is not None, entry
    assert entry["limit"] is None, entry
    sets = ImpactLevel.limit_bed_sets
    assert entry["bed_sets"]["sets"] == sets >= 2
    assert all(len(p["by_bed_set"]) == sets and p["expected_z"] < 4.0 for p in entry["probes"]), entry
    far = max(entry["level_beds"]["probes"], key=lambda p: p["value"])
    assert far["expected_z"] > 4.0                      # the level's beds alone would have marked it
    beds = {c["bed_seed"] for c in sim.calls}
    expected = {LIMIT_BED_SET_STEP * s + r for s in range(1, sets + 1) for r in range(level.replicates)}
    assert expected <= beds
    assert beds - expected <= set(range(level.replicates + ImpactLevel.scatter_beds))


def test_a_real_effect_of_a_mechanism_that_rebuilds_the_beds_keeps_its_limit(monkeypatch):
    """The same stand-in with the effect on every bed: the independent bed sets confirm a limit near the
    level's beds' one; with ``limit_bed_sets`` 0 the level's beds' limit is reported as before, and a
    mechanism that keeps the beds (contact damping) is never measured on other beds."""
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    level, _ = _rebuilt_level(true_gain=1.0)
    entry = level.detection_limits(4.0)["porosity"]
    own = entry["level_beds"]["limit"]
    _, hi = level.setup.spec.allowed
    assert entry["limit"] is not None and abs(entry["limit"] - own) < 0.25 * (hi - level.setup.spec.baseline), entry
    assert all(min(p["by_bed_set"]) > 0 for p in entry["probes"] if not p.get("checked"))
    monkeypatch.setattr(ImpactLevel, "limit_bed_sets", 0)
    plain, _ = _rebuilt_level(true_gain=1.0)
    bare = plain.detection_limits(4.0)["porosity"]
    assert "level_beds" not in bare and bare["limit"] == own
    monkeypatch.setattr(ImpactLevel, "limit_bed_sets", 3)
    damping = BedSimulator(0.02)
    ImpactLevel(_observed(120), _Setup(), simulator=damping, replicates=3).detection_limits(4.0)
    assert max(c["bed_seed"] for c in damping.calls) < 1000


def test_a_consistent_report_names_no_candidate_and_says_which_limit_was_not_confirmed(monkeypatch, tmp_path):
    """The HTML report of consistent recordings: the candidates section says none was modelled (no empty
    table), and the detection table gives the level's own porosity limit as not confirmed on the bed sets."""
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.report import write_report
    monkeypatch.setattr(ImpactLevel, "bed_scatter", True)
    level, _ = _rebuilt_level(true_gain=0.0)
    result, samples = Diagnosis(level, seed=0).run(level.observed)
    assert result.verdict == "consistent" and not result.candidates
    write_report(result, samples, level, tmp_path)
    html = (tmp_path / "report.html").read_text()
    section = html[html.index('<section id="candidates">'):]
    section = section[:section.index("</section>")]
    assert "none modelled: the recordings are consistent" in section and "<table" not in section
    assert "on the level&#x27;s own beds, not confirmed on 3 independent bed sets" in html
    assert "(bed sets " in html


def test_bed_sets_need_a_simulator_with_beds():
    level = ImpactLevel(_observed(), _Setup(), simulator=lambda setup, conditions, seed=0, cache_dir=None,
                        progress=False: BedSimulator()(setup, conditions, seed=seed))
    with pytest.raises(InputError, match="bed_set"):
        level.simulate(None, None, 0, bed_set=1)


def test_inclined_ground_recordings_are_bed_frame_impacts_rotated_into_the_level_frame():
    """The out-of-catalogue control of the impact benchmark: the same beds and points as flat impacts at
    ``alpha_in - dip``, their reflected velocity rotated by the dip, recorded with the level-frame angle."""
    from rockpipe.diagnose import benchmark as bm
    rng = np.random.default_rng(4)
    conds = pd.DataFrame({"v_in": rng.uniform(4, 12, 48), "alpha_in": rng.choice([25.0, 45.0, 65.0, 85.0], 48),
                          "omega_in": np.zeros(48)})
    case = {"kind": "inclined_ground", "value": 6.0, "obs_seed": 1_005_000}
    obs = bm.impact_observations(dict(case), _Setup(), conds, BedSimulator(), None)
    flat = bm.impact_observations({**case, "kind": "null"}, _Setup(), conds.assign(alpha_in=conds["alpha_in"] - 6.0),
                                  BedSimulator(), None)
    d = np.radians(6.0)
    np.testing.assert_array_equal(obs["alpha_in"], conds["alpha_in"])
    np.testing.assert_allclose(obs["vt_out"], flat["vt_out"] * np.cos(d) + flat["vn_out"] * np.sin(d))
    np.testing.assert_allclose(obs["vn_out"], flat["vn_out"] * np.cos(d) - flat["vt_out"] * np.sin(d))
    np.testing.assert_allclose(obs["omega_out"], flat["omega_out"])
    assert (obs["vn_out"] < flat["vn_out"]).all()                # the dip turns part of vt into -vn
    # drawn by the benchmark in place of the denser boulder, scored as out of the catalogue
    cases = bm.impact_cases(8, 3, _Setup(), ["contact_damping"])
    inclined = [c for c in cases if c["kind"] == "inclined_ground"]
    assert inclined and all(bm.INCLINED_GROUND_DIP[0] <= c["value"] <= bm.INCLINED_GROUND_DIP[1] for c in inclined)
    assert "dense_boulder" not in {c["kind"] for c in cases} and "inclined_ground" in bm.OUT_OF_CATALOGUE
    assert bm.impact_truth(inclined[0], _Setup()).restitution == 1.0           # the described set-up
