"""Mismatch discovery (rockpipe.diagnose): the method on fixed small cases.

Impact-level cases use a tiny analytic stand-in simulator (no DEM); trajectory-level cases use the
real trajectory engine on the small synthetic slope with few boulders.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from rockpipe.diagnose import diagnose_impact, diagnose_trajectory
from rockpipe.diagnose.fit import kde_log_likelihood, loo_compare, profile_estimate
from rockpipe.diagnose.locate import (Component, benjamini_hochberg, chi2_discrepancy, compare_components,
                                      realisation_variance)
from rockpipe.errors import InputError


# -- the method's pieces --------------------------------------------------------------------
def test_benjamini_hochberg_matches_definition():
    p = np.array([0.01, 0.04, 0.03, 0.5, 0.002])
    q = benjamini_hochberg(p)
    order = np.argsort(p)
    n = len(p)
    expect = np.empty(n)
    running = 1.0
    for rank in range(n, 0, -1):
        i = order[rank - 1]
        running = min(running, p[i] * n / rank)
        expect[i] = running
    np.testing.assert_allclose(q, expect)


def test_compare_components_finds_a_shift_and_only_it():
    rng = np.random.default_rng(3)
    comps = [Component("a", "all"), Component("b", "all"), Component("c", "all", binary=True)]
    sim = {("a", "all"): rng.normal(0, 1, 3000), ("b", "all"): rng.normal(5, 2, 3000),
           ("c", "all"): (rng.random(3000) < 0.3).astype(float)}
    obs = {("a", "all"): rng.normal(0.5, 1, 200), ("b", "all"): rng.normal(5, 2, 200),
           ("c", "all"): (rng.random(200) < 0.3).astype(float)}
    t = compare_components(obs, sim, comps).set_index("quantity")
    assert bool(t.loc["a", "significant"]) and abs(t.loc["a", "effect_size"] - 0.5) < 0.2
    assert not t.loc["b", "significant"] and not t.loc["c", "significant"]


def test_realisation_variance_makes_one_realisation_consistent_with_its_ensemble():
    # each random-field realisation shifts the mean by N(0, 1); the recordings are one realisation
    rng = np.random.default_rng(5)
    comps = [Component("a", "all")]
    offsets = rng.normal(0, 1, 5)
    parts = [{("a", "all"): rng.normal(m, 0.5, 750)} for m in offsets[:4]]
    sim = {("a", "all"): np.concatenate([p[("a", "all")] for p in parts])}
    obs = {("a", "all"): rng.normal(offsets[4], 0.5, 300)}
    rv = realisation_variance(parts, comps)
    spread = np.var([p[("a", "all")].mean() for p in parts], ddof=1)
    mc = np.mean([p[("a", "all")].var(ddof=1) / 750 for p in parts])     # Monte Carlo part, not counted twice
    assert rv[("a", "all")] == pytest.approx((spread - mc) * 1.25)
    plain = compare_components(obs, sim, comps)
    with_rv = compare_components(obs, sim, comps, realisation_var=rv)
    assert abs(with_rv["z"].iloc[0]) < abs(plain["z"].iloc[0])
    assert chi2_discrepancy(obs, sim, comps, rv) < chi2_discrepancy(obs, sim, comps)
    assert bool(plain["significant"].iloc[0]) and not bool(with_rv["significant"].iloc[0])
    # a shift far beyond the realisations' scatter is still located
    far = {("a", "all"): rng.normal(sim[("a", "all")].mean() + 8 * np.sqrt(spread), 0.5, 300)}
    assert bool(compare_components(far, sim, comps, realisation_var=rv)["significant"].iloc[0])


def test_null_z_is_calibrated_for_a_heavy_tailed_quantity():
    # passing heights are heavy-tailed: a few hundred recordings usually miss the tail, so their own
    # variance is too small and a Welch z raises false alarms; the null z uses the simulated variance
    from rockpipe.diagnose.locate import null_z, welch_z
    from scipy import stats
    rng = np.random.default_rng(11)
    sim = rng.lognormal(0.0, 1.6, 3000)
    p_null, p_welch = [], []
    for _ in range(300):
        obs = rng.lognormal(0.0, 1.6, 300)
        p_null.append(2 * stats.norm.sf(abs(null_z(obs, sim))))
        p_welch.append(2 * stats.norm.sf(abs(welch_z(obs, sim)[0])))
    rate_null, rate_welch = np.mean(np.array(p_null) < 0.01), np.mean(np.array(p_welch) < 0.01)
    assert rate_null <= 0.025 < rate_welch


def test_min_effect_keeps_a_tiny_detected_shift_out_of_the_mismatch():
    rng = np.random.default_rng(2)
    comps = [Component("a", "all")]
    sim = {("a", "all"): rng.normal(0, 1, 200000)}
    obs = {("a", "all"): rng.normal(0.05, 1, 100000)}        # z ~ 15, effect 0.05 sd
    assert not compare_components(obs, sim, comps)["significant"].iloc[0]
    assert compare_components(obs, sim, comps, min_effect=0.0)["significant"].iloc[0]


def _realisation_world(rng, K=12, R=16, scale=10.0):
    """Component means of R realisations whose shifts span two fixed patterns (plus sampling noise)."""
    patterns = np.linalg.qr(rng.standard_normal((K, K)))[0]
    span, ortho = patterns[:, :2], patterns[:, 5]
    n = 400

    def sample(shift):
        return {(f"q{k}", "all"): rng.normal(shift[k], 1.0, n) for k in range(K)}

    parts = [sample(span @ rng.normal(0, scale, 2)) for _ in range(R)]
    comps = [Component(f"q{k}", "all") for k in range(K)]
    return parts, comps, span, ortho, sample


def test_realisation_check_accepts_a_new_realisation_and_rejects_another_pattern():
    from rockpipe.diagnose.locate import realisation_check, realisations
    rng = np.random.default_rng(8)
    parts, comps, span, ortho, sample = _realisation_world(rng)
    new = sample(span @ rng.normal(0, 10.0, 2))
    other = sample(ortho * 5.0)                                   # a pattern no realisation makes
    assert realisation_check(new, parts)["p"] >= 0.2
    assert realisation_check(other, parts)["p"] < 0.1
    # component by component, a diagonal realisation variance tolerates the other pattern; the
    # low-rank model (each component given the others) flags it, and not a new realisation
    rz = realisations(parts, comps)
    pooled = {c.key: np.concatenate([p[c.key] for p in parts]) for c in comps}
    assert not compare_components(other, pooled, comps, realisation_var=rz.var)["significant"].any()
    assert compare_components(other, pooled, comps, realisation_var=rz)["significant"].sum() >= 3
    assert not compare_components(new, pooled, comps, realisation_var=rz)["significant"].any()
    assert chi2_discrepancy(new, pooled, comps, rz) + 20 < chi2_discrepancy(other, pooled, comps, rz)


def test_signature_fit_charges_a_random_field_for_its_width():
    from rockpipe.diagnose.name import fit_signature
    rng = np.random.default_rng(4)
    K = 10
    e, w, s = np.full(K, 0.05), np.full(K, 0.001), np.zeros(K)
    U = rng.standard_normal((K, 3))                                # realisation patterns, standardized
    along = U @ np.array([0.8, -0.5, 0.3])
    ortho = rng.standard_normal(K)
    ortho -= U @ np.linalg.lstsq(U, ortho, rcond=None)[0]
    ortho *= np.linalg.norm(along) / np.linalg.norm(ortho)
    fa, fo = fit_signature(along, e, s, w, U=U), fit_signature(ortho, e, s, w, U=U)
    assert fa["share_explained"] > 0.9 and fo["share_explained"] < 0.2
    assert fa["penalty"] > 0                                        # the width is paid for


def test_kde_loo_does_not_penalise_a_sharp_correct_predictive():
    # most boulders roll over a line (heights within mm of one value), a few fly: a peaked predictive
    rng = np.random.default_rng(6)

    def heights(n):
        fly = rng.random(n) < 0.15
        h = rng.normal(0.5, 0.004, n)
        h[fly] += rng.exponential(2.0, fly.sum())
        return np.column_stack([h, rng.normal(3.0, 0.2, n)])

    obs = heights(300)
    a = kde_log_likelihood(obs, heights(3000), draws=20, seed=1)
    b = kde_log_likelihood(obs, heights(3000), draws=20, seed=2)
    same = loo_compare(a, b)
    assert abs(same["elpd_diff"]) < 4 * same["dse"] + 10          # same model, another Monte Carlo sample
    wide = kde_log_likelihood(obs, heights(3000) * [1.0, 1.0] + rng.normal(0, [0.3, 0.0], (3000, 2)), seed=3)
    assert loo_compare(wide, a)["elpd_diff"] > 50


def test_profile_estimate_recovers_the_minimum_and_an_interval():
    x = np.linspace(0, 1, 7)
    chi2 = 100 * (x - 0.4) ** 2 + 3
    est = profile_estimate(x, chi2, (0, 1))
    assert abs(est["estimate"] - 0.4) < 0.02
    # chi2 <= min + 3.84 <=> |x - 0.4| <= 0.196 (the grid interpolation widens it a little)
    assert 0.15 < est["low"] < 0.25 and 0.55 < est["high"] < 0.65


def test_loo_prefers_the_predictive_that_generated_the_data():
    rng = np.random.default_rng(0)
    obs = rng.normal(0, 1, (150, 1))
    good = kde_log_likelihood(obs, rng.normal(0, 1, (2000, 1)), draws=10)
    bad = kde_log_likelihood(obs, rng.normal(1.5, 1, (2000, 1)), draws=10)
    loo = loo_compare(bad, good)
    assert loo["elpd_diff"] > 3 * loo["dse"] > 0


# -- impact level with a stand-in simulator ------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Spec:
    name: str
    parameter: str
    units: str
    baseline: float
    allowed: tuple
    doc: str


@dataclasses.dataclass(frozen=True)
class ToySetup:
    """Stand-in set-up: restitution scales vn_out, rolling friction scales omega_out and vt_out a little."""

    restitution: float = 1.0
    rolling_friction: float = 0.0
    cohesion: float = 0.0          # out of the catalogue: removes a fixed speed from vn_out

    SPECS = {"contact_damping": _Spec("contact_damping", "restitution", "-", 1.0, (0.1, 1.0), "damping"),
             "rolling_resistance": _Spec("rolling_resistance", "rolling_friction", "-", 0.0, (0.0, 1.0), "roll")}

    def mechanism_spec(self, name):
        if name not in self.SPECS:
            raise InputError("mechanism", name, f"one of {list(self.SPECS)}")
        s = self.SPECS[name]
        return dataclasses.replace(s, baseline=self.restitution if name == "contact_damping" else
                                   self.rolling_friction)

    def with_mechanism(self, name, value):
        s = self.mechanism_spec(name)
        if not s.allowed[0] <= value <= s.allowed[1]:
            raise InputError(f"{name}.{s.parameter}", value, f"in {s.allowed}")
        field = "restitution" if name == "contact_damping" else "rolling_friction"
        return dataclasses.replace(self, **{field: float(value)})

    def to_dict(self):
        return dataclasses.asdict(self)


def toy_simulator(setup, conditions, *, seed=0, cache_dir=None, progress=False):
    rng = np.random.default_rng(seed)
    n = len(conditions)
    a = np.radians(conditions["alpha_in"].to_numpy())
    v = conditions["v_in"].to_numpy()
    en = 0.45 * setup.restitution ** 0.7 * (1 + 0.15 * rng.standard_normal(n))
    vn = np.maximum(en * v * np.sin(a) - setup.cohesion, 0.01)
    vt = (0.75 - 0.15 * setup.rolling_friction) * v * np.cos(a) * (1 + 0.1 * rng.standard_normal(n))
    om = (1 - 0.6 * setup.rolling_friction) * vt / 0.3 * (1 + 0.1 * rng.standard_normal(n))
    out = conditions.copy()
    out["vt_out"], out["vn_out"], out["omega_out"], out["status"] = vt, vn, om, "ok"
    return out


toy_simulator.mechanisms = ("contact_damping", "rolling_resistance")


def _toy_observed(setup, n=120, seed=99):
    rng = np.random.default_rng(seed)
    cond = pd.DataFrame({"v_in": rng.uniform(4, 12, n), "alpha_in": rng.choice([25.0, 45.0, 65.0, 85.0], n),
                         "omega_in": np.zeros(n)})
    return toy_simulator(setup, cond, seed=seed).drop(columns="status")


def test_impact_null_case_is_consistent(tmp_path):
    r = diagnose_impact(_toy_observed(ToySetup()), ToySetup(), tmp_path, simulator=toy_simulator, progress=False,
                        replicates=4)
    assert r.verdict == "consistent" and r.mismatch == [] and r.mechanism is None
    rep = json.loads((tmp_path / "report.json").read_text())
    assert {"verdict", "mismatch", "mechanism", "parameters", "candidates", "fit_before", "fit_after"} <= set(rep)


def test_impact_hidden_damping_is_named_with_an_interval(tmp_path):
    truth = ToySetup().with_mechanism("contact_damping", 0.45)
    r = diagnose_impact(_toy_observed(truth), ToySetup(), tmp_path, simulator=toy_simulator, progress=False,
                        replicates=4, grid_points=7)
    assert r.verdict == "missing_physics"
    assert r.mechanism["name"] == "contact_damping"
    assert isinstance(r.mechanism["look_alikes"], list)
    assert all(a["name"] != "contact_damping" for a in r.mechanism["look_alikes"])
    assert r.parameters["low"] <= 0.45 <= r.parameters["high"]
    assert any(m["quantity"] in ("vn_out", "e_n") for m in r.mismatch)
    assert r.fit_after["chi2"] < r.fit_before["chi2"] and r.fit_after["loo"]["elpd_diff"] > 0
    html = (tmp_path / "report.html").read_text()
    assert "data:image/png;base64," in html and "contact_damping" in html
    # the located checks with the units of their means, in report.json and in the page
    units = {m["quantity"]: m["units"] for m in r.mismatch}
    assert {units.get("vn_out", "m/s"), units.get("vt_out", "m/s")} == {"m/s"} and units.get("e_n", "-") == "-"
    assert "<th>units</th>" in html and '<th class="num">standardized difference</th>' in html
    assert "<td>restitution [-]</td>" in html                  # each candidate's parameter with its units
    # checks the impact level does not make are no columns of dashes; every table scrolls within the page
    assert "omnibus p after</th>" in html and "explains</th>" in html
    assert "goodness of fit p" not in html and "realisation check p" not in html
    assert html.count('<div class="table-wrap"><table>') == html.count("<table>") > 3


@dataclasses.dataclass(frozen=True)
class TwinSetup(ToySetup):
    """A catalogue with a perfect look-alike: ``twin_damping`` acts on the restitution as damping does."""

    SPECS = {**ToySetup.SPECS,
             "twin_damping": _Spec("twin_damping", "restitution", "-", 1.0, (0.1, 1.0), "twin")}

    def mechanism_spec(self, name):
        if name == "twin_damping":
            return dataclasses.replace(self.SPECS[name], baseline=self.restitution)
        return ToySetup.mechanism_spec(self, name)

    def with_mechanism(self, name, value):
        return ToySetup.with_mechanism(self, "contact_damping" if name == "twin_damping" else name, value)


def twin_simulator(setup, conditions, **kw):
    return toy_simulator(setup, conditions, **kw)


twin_simulator.mechanisms = ("contact_damping", "twin_damping")


def test_a_look_alike_that_explains_as_well_is_reported_beside_the_named_mechanism(tmp_path):
    truth = TwinSetup().with_mechanism("contact_damping", 0.45)
    r = diagnose_impact(_toy_observed(truth), TwinSetup(), tmp_path, simulator=twin_simulator, progress=False,
                        replicates=4, grid_points=7)
    assert r.verdict == "missing_physics" and r.mechanism["name"] in ("contact_damping", "twin_damping")
    other = ({"contact_damping", "twin_damping"} - {r.mechanism["name"]}).pop()
    assert [a["name"] for a in r.mechanism["look_alikes"]] == [other]
    assert abs(r.mechanism["look_alikes"][0]["estimate"] - 0.45) < 0.05       # fitted to the same truth
    assert json.loads((tmp_path / "report.json").read_text())["mechanism"]["look_alikes"][0]["name"] == other
    html = (tmp_path / "report.html").read_text()
    assert f"Look-alikes. The recordings do not tell {r.mechanism['name']} from {other} (everywhere)" in html
    assert f"do not tell it from {other} (everywhere)" in html                   # the summary's sentence


def test_impact_signature_tests_can_be_switched_off_and_are_checked(tmp_path):
    r = diagnose_impact(_toy_observed(ToySetup()), ToySetup(), tmp_path, simulator=toy_simulator, progress=False,
                        replicates=2, grid_points=3, signature_tests=False)
    assert r.setup["signature_tests"] is False
    assert not any(m["quantity"] == "signature" for m in r.mismatch)
    with pytest.raises(InputError, match="signature_tests"):
        diagnose_impact(_toy_observed(ToySetup()), ToySetup(), tmp_path, simulator=toy_simulator, progress=False,
                        signature_tests="yes")


def test_impact_out_of_catalogue_effect_is_unexplained(tmp_path):
    # a fixed loss of normal speed hits slow, grazing impacts hardest: restitution cannot mimic it
    truth = dataclasses.replace(ToySetup(), cohesion=1.2)
    r = diagnose_impact(_toy_observed(truth, n=200), ToySetup(), tmp_path, simulator=toy_simulator,
                        progress=False, replicates=4, grid_points=7)
    assert r.mismatch
    assert r.verdict == "unexplained" and r.mechanism is None
    # the page's fit after is the closest candidate's, and says it was not named
    closest = r.fit_after["closest_candidate"]
    assert f"<td>after (the closest, {closest}, fitted; not named)</td>" in (tmp_path / "report.html").read_text()


def test_impact_bad_observations_name_the_column(tmp_path):
    obs = _toy_observed(ToySetup()).drop(columns="vn_out")
    with pytest.raises(InputError, match="vn_out"):
        diagnose_impact(obs, ToySetup(), tmp_path, simulator=toy_simulator, progress=False)
    obs = _toy_observed(ToySetup())
    obs.loc[3, "alpha_in"] = 120.0
    with pytest.raises(InputError, match="alpha_in"):
        diagnose_impact(obs, ToySetup(), tmp_path, simulator=toy_simulator, progress=False)


# -- trajectory level on the synthetic slope ---------------------------------------------------
@pytest.fixture(scope="module")
def slope(tmp_path_factory):
    from rockpipe.diagnose.synthetic import write_synthetic_scenario
    from rockpipe.diagnose.trajectory import TrajectoryLevel
    path = write_synthetic_scenario(tmp_path_factory.mktemp("slope"), n_boulders=600)
    level = TrajectoryLevel(path, n_boulders=800, mechanisms=["zone_dissipation"])
    gen = TrajectoryLevel(path, n_boulders=250, mechanisms=["zone_dissipation"])
    level.simulate(None, None, 0)
    gen._axis, gen.l_ref, gen.pass_distances, gen.bands = level._axis, level.l_ref, level.pass_distances, level.bands
    return path, level, gen


def _obs_zone(gen, zone, factor, seed):
    cand = [c for c in gen.candidates() if c.location == f"zone {zone}"][0]
    return gen.simulate(cand, factor, seed)


def test_every_quantity_the_trajectory_level_checks_has_its_units(slope):
    from rockpipe.diagnose.locate import QUANTITY_UNITS
    path, level, gen = slope
    obs = gen.simulate(None, None, 4242)
    checked = {c.quantity for c in level.components(obs, level.simulate(None, None, 0))}
    assert {"runout", "H_max", "Ec_max"} <= checked and checked <= set(QUANTITY_UNITS)
    assert (QUANTITY_UNITS["Ec_max"], QUANTITY_UNITS["H_max"]) == ("kJ", "m")


def test_trajectory_null_case_is_consistent(slope, tmp_path):
    path, level, gen = slope
    obs = gen.simulate(None, None, 4242)
    r = diagnose_trajectory(obs, None, tmp_path, level=level, progress=False)
    assert r.verdict == "consistent", r.mismatch


def test_trajectory_hidden_zone_dissipation_is_located_and_fitted(slope, tmp_path):
    path, level, gen = slope
    obs = _obs_zone(gen, 2, 0.35, 4243)
    # one modelled candidate and a short bootstrap keep the unit test fast; the benchmark uses the defaults
    r = diagnose_trajectory(obs, None, tmp_path, level=level, progress=False, top_candidates=1, bootstrap=20)
    assert r.verdict == "missing_physics", (r.mismatch, r.candidates)
    assert (r.mechanism["name"], r.mechanism["location"]) == ("zone_dissipation", "zone 2")
    assert r.parameters["low"] <= 0.35 <= r.parameters["high"]
    assert r.fit_after["improved"]
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3


def test_trajectory_calibration_at_a_named_zone_holds_the_hidden_factor(slope, tmp_path):
    """Calibration mode at one location of a zone-located mechanism: the diagnosis weighs every zone, the
    calibration fits the zone asked for."""
    path, level, gen = slope
    obs = _obs_zone(gen, 2, 0.35, 4243)
    r = diagnose_trajectory(obs, None, tmp_path, level=level, progress=False, top_candidates=1, bootstrap=20,
                            calibrate="zone 2")
    c = r.calibration
    assert (c["mechanism"], c["location"], c["name"]) == ("zone_dissipation", "zone 2", "factor")
    assert c["baseline"] < c["low"] <= 0.35 <= c["high"]                # absent (0) is ruled out
    assert len(r.candidates) == len(level.candidates())                 # every zone was still a candidate
    assert json.loads((tmp_path / "report.json").read_text())["calibration"]["location"] == "zone 2"


def test_trajectory_cli_writes_the_report(slope, tmp_path):
    from rockpipe.cli import main
    path, level, gen = slope
    obs = gen.simulate(None, None, 4244)
    rows = [obs.stops.assign(line="")[["x", "y", "line"]],
            obs.lines[["line", "height", "energy"]]]
    csv = tmp_path / "obs.csv"
    pd.concat(rows, ignore_index=True).to_csv(csv, index=False)
    code = main(["diagnose", "trajectory", "--observed", str(csv), "--scenario", str(path), "--out",
                 str(tmp_path / "out"), "--boulders", "800", "--mechanisms", "zone_dissipation", "--quiet"])
    assert code == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["verdict"] == "consistent" and rep["level"] == "trajectory"


def test_trajectory_observations_are_validated(slope):
    from rockpipe.diagnose.trajectory import read_trajectory_observations
    with pytest.raises(InputError, match="energy"):
        read_trajectory_observations(pd.DataFrame({"line": ["L60"], "height": [1.0]}), ["L60"])
    with pytest.raises(InputError, match="observed line"):
        read_trajectory_observations(pd.DataFrame({"line": ["nope"], "height": [1.0], "energy": [3.0]}), ["L60"])
    with pytest.raises(InputError, match="height"):
        read_trajectory_observations(pd.DataFrame({"line": ["L60"], "height": [-1.0], "energy": [3.0]}), ["L60"])


def test_line_crossing_points_are_read_checked_and_become_components(slope):
    from rockpipe.diagnose.trajectory import TrajectorySample, read_trajectory_observations
    path, level, gen = slope
    obs = gen.simulate(None, None, 4245)
    assert obs.has_crossings                      # the engine records where each boulder crossed a line
    df = pd.concat([obs.stops.assign(line=""), obs.lines[["line", "height", "energy", "x", "y"]]],
                   ignore_index=True)
    back = read_trajectory_observations(df, level.line_names)
    assert back.has_crossings
    np.testing.assert_allclose(back.line_crossings("L60"), obs.line_crossings("L60"))
    keys = {c.key for c in level.components(back, level.simulate(None, None, 0))}
    assert ("crossing_lateral", "line L60") in keys and ("crossing_dispersion", "line L120") in keys
    f = level.features(back)
    np.testing.assert_allclose(f[("crossing_lateral", "line L60")], level.sl(obs.line_crossings("L60"))[1])
    # without crossing points there are no crossing components (recordings of heights and energies only)
    plain = read_trajectory_observations(df.drop(columns=["x", "y"]).iloc[len(obs.stops):], level.line_names)
    assert not plain.has_crossings
    assert not any(c.quantity.startswith("crossing_") for c in level.components(plain, level.simulate(None, None, 0)))
    # a crossing point with one coordinate is an error that names the columns
    bad = df.copy()
    bad.loc[len(obs.stops), "y"] = np.nan
    with pytest.raises(InputError, match="crossing x, y"):
        read_trajectory_observations(bad, level.line_names)


def test_recordings_that_name_their_release_get_a_cloud_per_release(tmp_path):
    """With two release points each boulder's release is recorded, read back, checked against the
    scenario's count, and gives per-release components; recordings without it get none."""
    from rockpipe.diagnose.synthetic import write_synthetic_scenario
    from rockpipe.diagnose.trajectory import TrajectoryLevel, read_trajectory_observations
    path = write_synthetic_scenario(tmp_path, n_releases=2, width=100, release_spacing=20)
    level = TrajectoryLevel(path, n_boulders=400, mechanisms=["zone_dissipation"])
    assert level.n_releases == 2
    np.testing.assert_array_equal(level.release_numbers([[4.0, 40.0], [4.0, 60.0], [5.0, 58.0]]), [1, 2, 2])
    base = level.simulate(None, None, 0)
    obs = level.simulate(None, None, 4250)
    assert obs.releases == [1, 2] and obs.has_releases
    # boulders from the first point (y = 40) stop on the y < 50 side of the slope, those from the second beyond it
    y, rel = obs.stops["y"].to_numpy(), obs.release_of("stops")
    assert np.median(y[rel == 1]) < 50.0 < np.median(y[rel == 2])
    df = pd.concat([obs.stops.assign(line=""), obs.lines[["line", "height", "energy", "x", "y", "release"]]],
                   ignore_index=True)
    back = read_trajectory_observations(df, level.line_names, level.n_releases)
    assert back.releases == [1, 2]
    keys = {c.key for c in level.components(back, base)}
    assert {("lateral", "release 1"), ("runout", "release 2"), ("lateral_dispersion", "release 2"),
            ("crossing_lateral", "line L60, release 1")} <= keys
    comps = level.components(back, base)
    groups = level.common_shift_groups(comps)
    assert [comps[k].key for k in groups["lateral by release"]] == [("lateral", "release 1"), ("lateral", "release 2")]
    f = level.features(back)
    np.testing.assert_allclose(f[("lateral", "release 2")], level.sl(back.stops[["x", "y"]].to_numpy()[rel == 2])[1])
    # the stop density given the release: one log-likelihood column per recording, as without releases
    assert level.log_likelihood(back, base, 3).shape == (3, len(back.stops) + len(back.lines))
    plain = read_trajectory_observations(df.drop(columns="release"), level.line_names, level.n_releases)
    assert not plain.has_releases
    assert not any("release" in c.where for c in level.components(plain, base))
    with pytest.raises(InputError, match=r"observed release.*1 to 2"):
        read_trajectory_observations(df.assign(release=3), level.line_names, level.n_releases)
    with pytest.raises(InputError, match="observed release"):
        read_trajectory_observations(df.assign(release=df["release"].where(df.index != 4, 1.5)), level.line_names, 2)
    # a row may leave its release empty: it stays out of the per-release strata, not out of the likelihood
    part = read_trajectory_observations(df.assign(release=df["release"].where(df.index >= 10)), level.line_names, 2)
    assert part.has_releases and len(level.features(part)[("lateral", "release 1")]) < len(f[("lateral", "release 1")])
    assert level.log_likelihood(part, base, 2).shape == (2, len(back.stops) + len(back.lines))
    # replicate recording sets keep the releases only when the recordings have them
    assert level.replicate_observations(back, None, None, 1, 9)[0].has_releases
    assert "release" not in level.replicate_observations(plain, None, None, 1, 9)[0].stops.columns


def test_the_common_shift_test_finds_clouds_moved_together_not_each_its_own_way():
    """Four release clouds shifted alike (a tilt) are found; the same shifts with mixed signs (a field
    moving each cloud its own way) are not; under the null the p-value is calibrated."""
    from rockpipe.diagnose.locate import common_shift_test
    rng = np.random.default_rng(5)
    ref = rng.normal(size=(79, 6))
    groups = {"lateral by release": [0, 1, 2, 3], "single": [5]}
    together = common_shift_test(np.r_[np.full(4, -1.8), 0.0, 0.0], ref, groups)
    apart = common_shift_test(np.r_[-1.8, 1.8, -1.8, 1.8, 0.0, 0.0], ref, groups)
    assert together["p"] <= 0.05 and together["group"] == "lateral by release"
    assert apart["p"] > 0.3
    # scale-free: a field fitted at too small an amplitude (reference z three times narrower, the
    # recordings' own field moving each cloud three times further, its own way) is not rejected
    assert common_shift_test(np.r_[-5.4, 5.4, -5.4, 5.4, 0.0, 0.0], ref / 3, groups)["p"] > 0.3
    p = np.array([common_shift_test(rng.normal(size=6), rng.normal(size=(79, 6)), groups)["p"] for _ in range(300)])
    assert 0.01 <= np.mean(p <= 0.05) <= 0.1, np.mean(p <= 0.05)
    # a group of one component is no family; nothing to test gives p = 1
    assert common_shift_test(np.zeros(6), ref, {"single": [5]})["p"] == 1.0


def test_an_ensemble_goodness_of_fit_adds_the_common_shift_test_only_when_the_level_asks():
    """With ``common_shift_gof`` an ensemble's test runs on ENSEMBLE_GOF_SETS sets and combines the
    deviance and the common shift by Bonferroni: recordings whose four clouds moved together fail it;
    without the switch the test is the deviance alone on GOF_SETS sets."""
    from rockpipe.diagnose import core
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.locate import Component, chi2_discrepancy, realisations

    comps = [Component("lateral", f"release {r}") for r in range(1, 5)]
    rng = np.random.default_rng(11)

    def draw(shift, n=60):
        # each cloud its own realisation offset (sd 1) plus sampling scatter; ``shift`` moves all alike
        return {c.key: rng.normal(rng.normal() + shift, 1.0, n) for c in comps}

    class Level:
        common_shift_gof = True

        def features(self, s):
            return s

        def common_shift_groups(self, components):
            return {"lateral by release": list(range(len(components)))}

        def replicate_observations(self, observed, cand, value, n_sets, seed):
            return [draw(0.0) for _ in range(n_sets)]

    parts = [draw(0.0, 200) for _ in range(16)]
    fit_f = {c.key: np.concatenate([p[c.key] for p in parts]) for c in comps}
    rv = realisations(parts, comps)
    level = Level()
    moved = draw(4.0)
    gof, sets = Diagnosis(level)._goodness_of_fit(moved, None, 1.0, fit_f, rv, comps,
                                                 chi2_discrepancy(moved, fit_f, comps, rv))
    assert len(sets) == core.ENSEMBLE_GOF_SETS
    assert gof["sets"] == core.ENSEMBLE_GOF_SETS and gof["common_shift"]["p"] == 1 / (core.ENSEMBLE_GOF_SETS + 1)
    assert gof["p"] == min(1.0, 2 * min(gof["common_shift"]["p"], gof["common_shift"]["p_deviance"])) < core.MIN_GOF_P
    level.common_shift_gof = False
    plain, _ = Diagnosis(level)._goodness_of_fit(moved, None, 1.0, fit_f, rv, comps, gof["chi2"])
    assert plain["sets"] == core.GOF_SETS and "common_shift" not in plain


def test_the_decorrelated_statistic_counts_a_duplicated_component_once_and_is_calibrated():
    """The plain sum of squared z counts a component given twice twice; the Mahalanobis distance with
    the reference sets' shrunk correlation adds well under its own term (measured 36-52 % over 5
    seeds: the shrinkage towards independence keeps part of it). Under the null its p-value is
    uniform enough."""
    from rockpipe.diagnose.locate import decorrelated_statistic
    rng = np.random.default_rng(3)
    ref = rng.normal(size=(39, 6))
    obs = np.array([2.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    once = decorrelated_statistic(obs, ref)
    twice = decorrelated_statistic(np.r_[obs, 2.5], np.column_stack([ref, ref[:, 0]]))
    own_term = ((2.5 - ref[:, 0].mean()) / ref[:, 0].std(ddof=1)) ** 2      # what the plain sum would add
    assert 0.0 < twice["statistic"] - once["statistic"] < 0.6 * own_term
    assert twice["components"] == 7 and 0.0 <= twice["shrinkage"] <= 1.0
    # a shift of every component far beyond the sets is found; null recordings are not
    assert decorrelated_statistic(np.full(6, 4.0), ref)["p"] <= 1 / 40
    p = np.array([decorrelated_statistic(rng.normal(size=6), rng.normal(size=(39, 6)))["p"] for _ in range(300)])
    assert 0.01 <= np.mean(p <= 0.05) <= 0.11, np.mean(p <= 0.05)
    # a stratum the fitted model never reaches is a 5-sigma miss; a component undefined in the recordings drops out
    miss = decorrelated_statistic(np.r_[obs, np.inf], np.column_stack([ref, ref[:, 0]]))
    assert miss["statistic"] >= once["statistic"] + 24 and miss["components"] == 6
    assert decorrelated_statistic(np.r_[obs, np.nan], np.column_stack([ref, ref[:, 0]]))["components"] == 6


def test_benchmark_scores_and_confusion():
    from rockpipe.diagnose.benchmark import format_confusion, overlap, summarize
    rows = [{"kind": "null", "predicted": "consistent", "verdict": "consistent", "named": None, "correct": True,
             "fit_improved": False},
            {"kind": "zone_dissipation", "predicted": "zone_dissipation", "verdict": "missing_physics",
             "named": "zone_dissipation", "correct": True, "fit_improved": True},
            {"kind": "forest", "predicted": "zone_dissipation", "verdict": "missing_physics",
             "named": "zone_dissipation", "correct": False, "fit_improved": True},
            {"kind": "side_slope", "predicted": "unexplained", "verdict": "unexplained", "named": None,
             "correct": True, "fit_improved": False}]
    s = summarize(rows, "trajectory", 5)
    assert s["scores"]["effect_correct_rate"] == 0.5 and s["scores"]["null_consistent_rate"] == 1.0
    assert s["scores"]["out_of_catalogue_unexplained"] == 1 and not s["scores"]["targets_met"]
    assert s["confusion"]["forest"]["zone_dissipation"] == 1
    assert "forest" in format_confusion(s)
    assert overlap((0, 10), (5, 20)) == 5 and overlap((0, 1), (2, 3)) == 0
    # rows recorded before look-alikes were reported have none; a right name with one is counted apart
    assert s["scores"]["correct_with_look_alikes"] == 0 and "look-alike" not in format_confusion(s)
    rows[1]["look_alikes"], rows[2]["look_alikes"] = ["forest"], ["terrain_roughness"]
    s = summarize(rows, "trajectory", 5)
    assert s["scores"]["correct_with_look_alikes"] == 1 and s["scores"]["effect_correct"] == 1
    assert "reported with a look-alike (another mechanism explaining within 2 SE of PSIS-LOO): 1" in format_confusion(s)


def test_benchmark_counts_the_effect_cases_beyond_the_detection_limit():
    """Cases the recordings could reveal (beyond the diagnosis's own limit) are scored apart as well; the
    targets still count every effect case."""
    from rockpipe.diagnose.benchmark import beyond_detection_limit, format_confusion, summarize
    det = {"porosity": {"baseline": 0.165, "limit": 0.25}, "rolling_resistance": {"baseline": 0.0, "limit": None}}
    rows = []
    for kind, value, predicted in (("porosity", 0.26, "porosity"), ("porosity", 0.2, "consistent"),
                                   ("rolling_resistance", 0.5, "consistent"), ("null", None, "consistent")):
        c = {"kind": kind, "value": value}
        rows.append({**c, "predicted": predicted, "verdict": "consistent" if predicted == "consistent" else
                     "missing_physics", "named": None if predicted == "consistent" else predicted,
                     "correct": predicted == kind or (kind == "null" and predicted == "consistent"),
                     "fit_improved": predicted == kind, "detectable": beyond_detection_limit(c, det)})
    assert [r["detectable"] for r in rows] == [True, False, False, None]
    s = summarize(rows, "impact", 5)["scores"]
    assert (s["effect_detectable_cases"], s["effect_detectable_correct"]) == (1, 1)
    assert s["effect_correct"] == 1 and s["effect_cases"] == 3 and not s["targets_met"]
    assert s["effect_scored_on"] == "all" and s["effect_resolvable_cases"] == 3
    assert "detection limit: right 1/1" in format_confusion(summarize(rows, "impact", 5))


def test_benchmark_scores_the_naming_target_on_the_cases_the_design_can_resolve():
    """Cases drawn beyond the design's limit (``resolvable``, known before the draw) carry the naming
    target; the ones whose mechanism the design cannot resolve anywhere in the span are shown apart, and
    the score counting every effect case is printed too. The other targets are unchanged."""
    from rockpipe.diagnose.benchmark import format_confusion, summarize
    rows = []
    for kind, resolvable, predicted in (("porosity", False, "consistent"), ("soil_depth", True, "soil_depth"),
                                        ("contact_damping", True, "contact_damping"), ("null", None, "consistent"),
                                        ("dense_boulder", None, "consistent")):
        c = {"kind": kind, "value": None if resolvable is None else 0.5}
        if resolvable is not None:
            c["resolvable"] = resolvable
        right = predicted == kind or (kind in ("null", "dense_boulder") and predicted == "consistent")
        rows.append({**c, "predicted": predicted, "verdict": "consistent" if predicted == "consistent" else
                     "missing_physics", "named": None if predicted == "consistent" else predicted,
                     "correct": right, "fit_improved": predicted == kind, "detectable": None})
    summary = summarize(rows, "impact", 5)
    s = summary["scores"]
    assert s["effect_scored_on"] == "resolvable"
    assert (s["effect_resolvable_cases"], s["effect_resolvable_correct"], s["effect_resolvable_rate"]) == (2, 2, 1.0)
    assert s["effect_correct_rate"] == pytest.approx(2 / 3)
    assert s["targets_met"] and not s["targets_met_counting_every_effect_case"]
    assert "beyond the design's detection limit: right 2/2" in format_confusion(summary)
    summary["design"] = {"detection": {"porosity": {"limit": None}, "soil_depth": {"limit": 1.7512}}}
    assert "limits: porosity none within the probes, soil_depth 1.751" in format_confusion(summary)
    summary["design"]["detection"]["grain_shape"] = {"limit": 3.640205, "bed_sets": {"sets": 3},
                                                     "level_beds": {"limit": 3.513815}}
    assert "grain_shape 3.64 (on 3 independent bed sets; the level's own beds: 3.514)" in format_confusion(summary)
    rows[1]["predicted"], rows[1]["correct"] = "porosity", False                # one resolvable case misnamed
    assert not summarize(rows, "impact", 5)["scores"]["targets_met"]


def test_band_location_is_scored_by_overlap():
    from rockpipe.diagnose.benchmark import band_located
    bands = [(0.0, 52.0), (26.0, 78.0), (52.0, 104.0), (78.0, 130.0), (104.0, 156.0)]
    area = (30.3, 77.2)
    assert band_located("band 26-78 m", area, bands)          # the most overlapping band
    assert not band_located("band 0-52 m", area, bands)       # 22 m of 47: less than half
    assert not band_located("band 104-156 m", area, bands)
    assert band_located("band 52-104 m", (55.0, 100.0), bands)
    assert not band_located("zone 2", area, bands)


def test_each_mechanism_gets_a_grid_fit_when_the_level_asks():
    """The linear signature ranking can put the right mechanism below several locations of another
    (seed 5113, dissipative zone 1): with ``model_each_mechanism`` its best location is modelled too."""
    from rockpipe.diagnose.core import MIN_SHARE, Diagnosis

    ranked = [{"mechanism": "terrain_roughness", "location": f"band {k}", "share_explained": 0.99 - 0.01 * k}
              for k in range(3)]
    ranked += [{"mechanism": "forest", "location": "band 1", "share_explained": 0.95},
               {"mechanism": "zone_dissipation", "location": "zone 1", "share_explained": 0.93},
               {"mechanism": "forest", "location": "band 2", "share_explained": 0.9},
               {"mechanism": "air_drag", "location": "everywhere", "share_explained": MIN_SHARE - 0.01}]

    class Lv:
        model_each_mechanism = False

    lv = Lv()
    labels = lambda: [(e["mechanism"], e["location"]) for e in Diagnosis(lv)._to_model(ranked)]
    assert labels() == [("terrain_roughness", f"band {k}") for k in range(3)]
    lv.model_each_mechanism = True
    assert labels() == [("terrain_roughness", f"band {k}") for k in range(3)] + [
        ("forest", "band 1"), ("zone_dissipation", "zone 1")]       # not forest twice, not below MIN_SHARE
    lv.locations_per_mechanism = 2
    assert labels() == [("terrain_roughness", f"band {k}") for k in range(3)] + [
        ("forest", "band 1"), ("zone_dissipation", "zone 1"), ("forest", "band 2")]
    ranked.insert(-1, {"mechanism": "zone_dissipation", "location": "zone 2", "share_explained": 0.5})
    ranked.insert(-1, {"mechanism": "zone_dissipation", "location": "zone 3", "share_explained": 0.4})
    lv.locations_per_mechanism = {"zone_dissipation": 3, "*": 1}
    assert labels() == [("terrain_roughness", f"band {k}") for k in range(3)] + [
        ("forest", "band 1"), ("zone_dissipation", "zone 1"), ("zone_dissipation", "zone 2"),
        ("zone_dissipation", "zone 3")]
    lv.locations_per_mechanism = {"zone_dissipation": None, "*": 1}     # None: every zone
    assert labels()[-3:] == [("zone_dissipation", f"zone {k}") for k in (1, 2, 3)]


def test_level_resolution_stops_the_refinement_and_floors_the_interval():
    """A level whose simulations change only in steps of its resolution (beds rebuilt for a rounded
    value): the fit never evaluates two values closer than half a step, and the interval is at least
    +- half a step around the estimate."""
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.impact import ImpactLevel

    step = 0.1

    def stepped(setup, conditions, *, seed=0, cache_dir=None, progress=False):
        return toy_simulator(dataclasses.replace(setup, restitution=max(0.1, round(setup.restitution / step) * step)),
                             conditions, seed=seed)

    stepped.mechanisms = ("contact_damping",)
    obs = _toy_observed(ToySetup().with_mechanism("contact_damping", 0.5), n=200)

    class SteppedLevel(ImpactLevel):
        def resolution(self, candidate):
            return step

    for cls, floored in ((ImpactLevel, False), (SteppedLevel, True)):
        level = cls(obs, ToySetup(), simulator=stepped, replicates=4, grid_points=5)
        result, _ = Diagnosis(level, seed=0, bootstrap=10).run(level.observed)
        assert result.verdict == "missing_physics" and result.mechanism["name"] == "contact_damping"
        entry = next(c for c in result.candidates if "grid" in c)
        v = np.sort(entry["grid"]["values"])
        if floored:
            assert np.diff(v).min() >= 0.5 * step - 1e-9
            p = result.parameters
            assert p["high"] - p["low"] >= step - 1e-9
            assert p["low"] <= p["estimate"] - 0.5 * step + 1e-9 or p["low"] == 0.1
        else:
            assert np.diff(v).min() < 0.5 * step          # without it the bisection crowds one bed's values


def _rolling_heights(rng, n, p_bounce, h_sd, log_energy_mean):
    """(passing height [m], log(1 + E / kJ)) at a line: most boulders roll (height within 0.1 mm of 0)."""
    h = np.where(rng.random(n) < p_bounce, np.abs(rng.normal(0, h_sd, n)), 1e-4 * rng.random(n))
    return np.column_stack([h, rng.normal(log_energy_mean, 0.5, n)])


def test_recording_resolution_keeps_a_spike_of_rolling_heights_from_deciding_the_score():
    """Without a recording resolution the model whose rolling boulders are the sharper spike wins
    by hundreds of nats although its energies are wrong; with it the model right on energy wins."""
    rng = np.random.default_rng(3)
    obs = _rolling_heights(rng, 300, 0.15, 0.1, 3.0)
    sharp_wrong = _rolling_heights(rng, 3000, 0.05, 0.05, 3.4)
    right = _rolling_heights(rng, 3000, 0.2, 0.15, 3.0)
    score = lambda sim, res: kde_log_likelihood(obs, sim, 5, resolution=res).mean(0).sum()
    assert score(sharp_wrong, None) > score(right, None) + 100
    assert score(right, (0.1, 0.05)) > score(sharp_wrong, (0.1, 0.05)) + 20


def test_ensemble_loo_density_is_the_exact_leave_one_out_mixture():
    from scipy.special import logsumexp

    from rockpipe.diagnose.trajectory import ensemble_loo_density
    rng = np.random.default_rng(0)
    L = rng.normal(-2.0, 0.7, (5, 8))
    got = ensemble_loo_density(L)
    for i in range(L.shape[1]):
        others = np.delete(L, i, axis=1).sum(1)
        w = np.exp(others - logsumexp(others))
        assert np.isclose(np.exp(got[i]), np.sum(w * np.exp(L[:, i])))
    # one realisation far more likely than the rest: the predictive is that realisation's density
    L[0] += 5.0
    assert np.allclose(ensemble_loo_density(L), L[0], atol=1e-6)


def test_min_share_each_lets_a_weak_leading_mechanism_be_modelled():
    from rockpipe.diagnose.core import MIN_SHARE, Diagnosis
    ranked = [{"mechanism": "contact_damping", "location": "everywhere", "share_explained": 0.9},
              {"mechanism": "rolling_resistance", "location": "everywhere", "share_explained": MIN_SHARE - 0.01},
              {"mechanism": "porosity", "location": "everywhere", "share_explained": 0.05}]

    class Lv:
        model_each_mechanism = True

    lv = Lv()
    names = lambda: [e["mechanism"] for e in Diagnosis(lv)._to_model(ranked)]
    assert names() == ["contact_damping"]
    lv.min_share_each = 0.1
    assert names() == ["contact_damping", "rolling_resistance"]


def test_a_moved_band_is_scored_by_its_overlap():
    from rockpipe.diagnose.benchmark import band_located
    bands = [(0.0, 52.0), (26.0, 78.0), (52.0, 104.0)]
    assert band_located("band 39.5-91.5 m", (48.0, 97.0), bands)      # 43.5 m of the 49 m area
    assert not band_located("band 13-39 m", (48.0, 97.0), bands)
    assert not band_located("band 78-130.5 m", (48.0, 97.0), bands)   # 19 m of a 49 m area


def test_goodness_of_fit_accepts_the_generating_model_and_rejects_a_mimic(slope):
    """Recordings of the fitted model itself score inside the simulated recording sets' deviances
    (p below 0.05 about 5 % of the time: measured 5/100 on this slope); a sideways tilt (out of the
    catalogue) fitted as the dissipative zone that best mimics it does not."""
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.locate import chi2_discrepancy

    path, level, gen = slope
    cand = [c for c in level.candidates() if c.location == "zone 2"][0]
    fitted = level.simulate(cand, 0.35, 7)
    fit_f = level.features(fitted)
    d = Diagnosis(level, seed=0)

    def p_value(obs):
        comps = level.components(obs, fitted)
        chi2 = chi2_discrepancy(level.features(obs), fit_f, comps)
        gof, _ = d._goodness_of_fit(obs, cand, 0.35, fit_f, None, comps, chi2)
        assert gof["sets"] >= 19 and gof["chi2"] == round(chi2, 3)
        return gof["p"]

    p_model = np.array([p_value(_obs_zone(gen, 2, 0.35, 4300 + k)) for k in range(20)])
    assert np.mean(p_model < 0.05) <= 0.2 and np.median(p_model) > 0.2, p_model
    assert p_value(gen.simulate(None, None, 4246, extra={"tilt_deg": 4.0})) <= 0.05
    sets = level.replicate_observations(gen.simulate(None, None, 4247), cand, 0.35, 3, 11)
    assert all(len(s.stops) == s.n_released > 0 for s in sets)
    assert not sets[0].stops.equals(sets[1].stops)            # each set its own boulders


def _modelled(base_ll, ll, *, ensemble=True, chi2=0.0, **entry):
    """A :class:`Modelled` stand-in of pointwise log-likelihood ``ll`` (draws, n) and deviance ``chi2``,
    its PSIS-LOO compared with ``base_ll``; an ensemble has 3 parts."""
    from types import SimpleNamespace

    from rockpipe.diagnose.core import Modelled
    m = Modelled(dict(entry), None, SimpleNamespace(parts=(1, 2, 3) if ensemble else ()), None, chi2, None,
                 {}, ll)
    m.loo = loo_compare(base_ll, ll)
    return m


def _centred(rng, sd, n=300):
    """Zero-mean pointwise noise (1, n) of standard deviation ``sd``: a pairwise SE of about sd sqrt(n)."""
    e = rng.normal(0.0, sd, (1, n))
    return e - e.mean()


def test_an_ensemble_is_named_over_a_deterministic_candidate_only_when_clearly_better():
    """One-standard-error rule: a random-field ensemble within one SE of an explaining deterministic
    candidate is not named; clearly better, it is."""
    from types import SimpleNamespace

    from rockpipe.diagnose.core import Diagnosis

    rng = np.random.default_rng(3)
    base = rng.normal(-2.0, 0.5, (20, 300))
    forest_ll = base + 0.05 + _centred(rng, 0.3)
    forest = _modelled(base, forest_ll, ensemble=False, mechanism="forest")
    # +9 nats over the forest with a pairwise SE of about 0.4 sqrt(300) = 6.9 (more than 1, less than
    # ENSEMBLE_MARGIN_SE = 2 standard errors); then +30
    rough_close = _modelled(base, forest_ll + 0.03 + _centred(rng, 0.4), mechanism="terrain_roughness")
    rough_far = _modelled(base, forest_ll + 0.1 + _centred(rng, 0.4), mechanism="terrain_roughness")
    d = Diagnosis(SimpleNamespace(), seed=0)
    assert rough_close.loo["elpd_diff"] > forest.loo["elpd_diff"]        # the ensemble scores higher ...
    assert d._choose([forest, rough_close]) is forest                    # ... but within one SE
    assert "loo_vs_chosen" in rough_close.entry
    assert d._choose([forest, rough_far]) is rough_far
    assert d._choose([rough_close]) is rough_close                       # no deterministic alternative


def test_mechanisms_the_recordings_cannot_tell_from_the_named_one_are_reported_as_look_alikes():
    """Another mechanism that explains within LOOK_ALIKE_SE standard errors of the named one's PSIS-LOO is
    listed beside it (best location per mechanism); one clearly worse, or the named mechanism elsewhere, is not."""
    from types import SimpleNamespace

    from rockpipe.diagnose.core import LOOK_ALIKE_SE, Diagnosis, look_alikes
    from rockpipe.diagnose.report import look_alike_text

    rng = np.random.default_rng(5)
    base = rng.normal(-2.0, 0.5, (20, 300))
    named_ll = base + 0.3 + _centred(rng, 0.3)

    def cand(mechanism, ll, location="everywhere", value=0.5):
        m = _modelled(base, ll, ensemble=False, chi2=10.0, mechanism=mechanism, location=location,
                      estimate={"estimate": value, "low": value - 0.1, "high": value + 0.1})
        m.candidate = SimpleNamespace(mechanism=mechanism, location=location, parameter="p", units="-")
        return m

    damping = cand("contact_damping", named_ll)
    near = cand("porosity", named_ll - 0.005 + _centred(rng, 0.3), value=0.24)     # about -1.5 nats, SE ~ 7
    far = cand("grain_shape", named_ll - 0.2 + _centred(rng, 0.3))                 # -60 nats
    elsewhere = cand("contact_damping", named_ll - 0.001 + _centred(rng, 0.3), location="zone 2")
    chosen = Diagnosis(SimpleNamespace(), seed=0)._choose([damping, near, far, elsewhere])
    assert chosen is damping
    alikes = look_alikes(chosen, [damping, near, far, elsewhere])
    assert [a["name"] for a in alikes] == ["porosity"]
    assert alikes[0]["estimate"] == 0.24 and alikes[0]["elpd_diff"] > -LOOK_ALIKE_SE * alikes[0]["dse"]
    assert far.entry["loo_vs_chosen"]["elpd_diff"] < -LOOK_ALIKE_SE * far.entry["loo_vs_chosen"]["dse"]
    assert look_alikes(chosen, [damping, far]) == []
    text = look_alike_text({"name": "contact_damping", "look_alikes": alikes})
    assert "do not tell it from porosity (everywhere) with p = 0.24" in text
    assert look_alike_text({"name": "contact_damping", "look_alikes": []}) == ""


def test_a_stratum_some_realisations_never_reach_stays_in_the_low_rank_model():
    from rockpipe.diagnose.locate import Component, realisations

    rng = np.random.default_rng(0)
    comps = [Component("H_max", "line far"), Component("runout", "all")]
    parts = [{("H_max", "line far"): rng.normal(1.0 + 0.3 * r, 0.1, 50 if r else 0),
              ("runout", "all"): rng.normal(100 + r, 2.0, 50)} for r in range(8)]
    rz = realisations(parts, comps)
    far = rz.means[("H_max", "line far")]
    assert len(far) == 8 and np.isfinite(far).all()
    assert far[0] == pytest.approx(far[1:].mean())      # the realisation without boulders there: no deviation
    parts[1][("H_max", "line far")] = np.zeros(0)
    parts[2][("H_max", "line far")] = np.zeros(1)
    parts[3][("H_max", "line far")] = np.zeros(0)
    parts[4][("H_max", "line far")] = np.zeros(0)
    assert ("H_max", "line far") not in realisations(parts, comps).means     # fewer than half reach it


def test_realisation_shifts_move_each_pattern_towards_the_recordings_without_using_them():
    from rockpipe.diagnose.trajectory import realisation_shifts

    rng = np.random.default_rng(1)
    shifts = rng.normal(0.0, 5.0, (16, 2))
    sims = [rng.normal(0.0, 1.0, (400, 2)) + d for d in shifts]
    obs = rng.normal(0.0, 1.0, (300, 2)) + np.array([7.0, -4.0])
    d = realisation_shifts(obs, sims)
    assert d.shape == (16, 300, 2)
    # each realisation is moved by about the recordings' displacement from it (gain near 1: tau >> se)
    assert np.allclose(d.mean(1), np.array([7.0, -4.0]) - shifts, atol=0.3)
    i = 5                                  # leave-one-out: recording i does not move its own shift
    loo_mean = np.delete(obs, i, axis=0).mean(0)
    assert np.allclose(d[:, i], (loo_mean - np.array([s.mean(0) for s in sims])) * (d[0, 0] / (
        np.delete(obs, 0, axis=0).mean(0) - sims[0].mean(0))), atol=1e-9)
    same = [rng.normal(0.0, 1.0, (400, 2)) for _ in range(16)]       # realisations that agree: no freedom
    assert np.abs(realisation_shifts(obs, same)).max() < 0.5


def test_realisation_shifts_ignore_non_finite_simulated_rows():
    from rockpipe.diagnose.trajectory import realisation_shifts

    rng = np.random.default_rng(2)
    sims = [rng.normal(r, 1.0, (50, 2)) for r in range(5)]
    sims[2][3] = np.nan                                  # e.g. a record whose energy is missing
    d = realisation_shifts(rng.normal(0.0, 1.0, (40, 2)), sims)
    assert np.isfinite(d).all() and np.abs(d).max() > 0.5


def test_the_checks_use_a_grid_like_simulation_and_psis_loo_the_richer_predictive():
    """A level's ``simulate_fitted`` (richer) feeds only the PSIS-LOO comparison: the checks, the
    deviance and the goodness-of-fit test of the fit use a simulation like the grid's, so the
    deviance after the fit is on the scale of the grid's and the baseline's."""
    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.impact import ImpactLevel

    obs = _toy_observed(ToySetup().with_mechanism("contact_damping", 0.5), n=200)
    rich, scored = [], []

    class RichLevel(ImpactLevel):
        def simulate_fitted(self, candidate, value, seed):
            s = self.simulate(candidate, value, seed + 1)        # another sample, told apart by identity
            rich.append(s)
            return s

        def log_likelihood(self, observed, sample, draws):
            scored.append(sample)
            return super().log_likelihood(observed, sample, draws)

    level = RichLevel(obs, ToySetup(), simulator=toy_simulator, replicates=4, grid_points=5)
    result, samples = Diagnosis(level, seed=0, bootstrap=0).run(level.observed)
    assert result.verdict == "missing_physics" and rich
    assert all(any(r is s for s in scored) for r in rich)            # every richer predictive is scored
    assert not any(samples["fitted"] is s for s in scored)          # the checked simulation is not
    assert not any(samples["fitted"] is r for r in rich)


def test_a_psis_loo_tie_of_the_same_kind_is_broken_by_the_deviance():
    """Two explaining candidates of one kind within TIE_SE pairwise standard errors of PSIS-LOO: the one
    with the lower deviance after the fit is named; clearly apart, the PSIS-LOO leader is, whatever its
    deviance."""
    from types import SimpleNamespace

    from rockpipe.diagnose.core import TIE_SE, Diagnosis

    rng = np.random.default_rng(5)
    base = rng.normal(-2.0, 0.5, (20, 300))
    lead_ll = base + 0.2 + _centred(rng, 0.3)
    leader = _modelled(base, lead_ll, chi2=150.0, location="band 104-156 m")
    # 3 nats behind with a pairwise SE of about 0.4 sqrt(300) = 6.9: a tie, and a lower deviance
    close = _modelled(base, lead_ll - 0.01 + _centred(rng, 0.4), chi2=116.0, location="band 78-130 m")
    # 60 nats behind (more than TIE_SE standard errors): not a tie, even with the lowest deviance
    far = _modelled(base, lead_ll - 0.2 + _centred(rng, 0.4), chi2=90.0, location="band 52-104 m")
    d = Diagnosis(SimpleNamespace(), seed=0)
    assert leader.loo["elpd_diff"] > close.loo["elpd_diff"] > far.loo["elpd_diff"]
    assert d._choose([leader, close]) is close
    assert close.entry["loo_vs_leader"]["elpd_diff"] >= -TIE_SE * close.entry["loo_vs_leader"]["dse"]
    assert d._choose([leader, far]) is leader
    assert far.entry["loo_vs_leader"]["elpd_diff"] < -TIE_SE * far.entry["loo_vs_leader"]["dse"]
    # a level without ties (the trajectory level): the PSIS-LOO leader, whatever the deviances
    close.entry.pop("loo_vs_leader")
    assert Diagnosis(SimpleNamespace(loo_tie_se=0.0), seed=0)._choose([leader, close]) is leader
    from rockpipe.diagnose.trajectory import TrajectoryLevel
    assert TrajectoryLevel.loo_tie_se == 0.0


def test_benchmark_recordings_drop_records_a_campaign_could_not_make():
    """A line crossing without a finite height (a tilted slope's far line) is not a recording."""
    from rockpipe.diagnose.benchmark import _recordable
    from rockpipe.diagnose.trajectory import TrajectorySample

    stops = pd.DataFrame({"x": [1.0, 2.0, np.nan], "y": [0.0, 1.0, 2.0]})
    lines = pd.DataFrame({"line": ["L1", "L1", "L2"], "height": [0.5, np.nan, 1.0], "energy": [3.0, 4.0, np.inf],
                          "speed": [1.0, 1.0, 1.0]})
    out = _recordable(TrajectorySample(stops, lines, 3))
    assert out.stops["x"].tolist() == [1.0, 2.0] and out.n_released == 2
    assert out.lines["height"].tolist() == [0.5]
    clean = TrajectorySample(stops.iloc[:2], lines.iloc[:1], 2)
    assert _recordable(clean) is clean


def test_an_interrupted_benchmark_resumes_after_its_finished_cases(tmp_path):
    """cases_so_far.json of the same draw is resumed; a row of another draw ends the resumed part."""
    import json

    from rockpipe.diagnose.benchmark import _finished_cases

    specs = [{"case": i, "kind": k, "obs_seed": 1_000_000 + 1000 * 7 + i} for i, k in enumerate(["null", "forest", "null"])]
    assert _finished_cases(tmp_path, specs) == []
    rows = [dict(s, verdict="consistent") for s in specs[:2]]
    (tmp_path / "cases_so_far.json").write_text(json.dumps(rows))
    assert [r["case"] for r in _finished_cases(tmp_path, specs)] == [0, 1]
    other = [dict(specs[0]), dict(specs[1], kind="zone_dissipation")]
    (tmp_path / "cases_so_far.json").write_text(json.dumps(other))
    assert [r["case"] for r in _finished_cases(tmp_path, specs)] == [0]
    (tmp_path / "cases_so_far.json").write_text("{not json")
    assert _finished_cases(tmp_path, specs) == []


@pytest.mark.slow
def test_the_generating_forest_predicts_its_recordings_at_least_as_well_as_a_mimic(tmp_path):
    """Oracle check of the trajectory PSIS-LOO: recordings of a forest (seed 7717 case 14 of the blind
    benchmark, 835 stems/ha at s 16-77 m) must not be predicted clearly better (by 2 pairwise standard
    errors) by a zone dissipation than by the forest that generated them (before the broad component
    of the kernel density carried the recording resolution: forest +101.6, zone 1 +307.4)."""
    from rockpipe.diagnose import benchmark as B
    from rockpipe.diagnose.name import Candidate
    from rockpipe.diagnose.synthetic import write_synthetic_scenario
    from rockpipe.diagnose.trajectory import TRAJECTORY_MECHANISMS, TrajectoryLevel, band_polygon

    path = write_synthetic_scenario(tmp_path / "scenario")
    lv = TrajectoryLevel(path, n_boulders=B.N_SIMULATED)
    gen = TrajectoryLevel(path, n_boulders=B.N_OBSERVED)
    lv.simulate(None, None, 0)
    gen._axis, gen.l_ref, gen.pass_distances, gen.bands = lv._axis, lv.l_ref, lv.pass_distances, lv.bands
    case = B.trajectory_cases(20, 7717, lv)[14]
    assert case["kind"] == "forest"
    obs = B.trajectory_observations(case, gen)

    def candidate(name, spec):
        m = TRAJECTORY_MECHANISMS[name]
        return Candidate(name, "x", m.parameter, m.units, m.baseline, m.allowed, (), "", spec)

    forest = candidate("forest", {"band": case["area"], "polygon": band_polygon(lv._origin, lv._axis, *case["area"])})
    zone = candidate("zone_dissipation", {"zone": 1})
    ll_forest = lv.log_likelihood(obs, lv.simulate(forest, case["value"], 7), 20)
    ll_zone = lv.log_likelihood(obs, lv.simulate(zone, 0.121, 7), 20)
    cmp = loo_compare(ll_forest, ll_zone)              # elpd(zone) - elpd(forest)
    assert cmp["elpd_diff"] <= 2.0 * cmp["dse"]


def test_the_broad_component_is_never_sharper_than_a_kernel():
    """Recordings and simulation all alike in one dimension (every boulder rolls past a line: height 0):
    the log density is that of the kernel with the recording resolution, not of a broad component
    of 4 x their (zero) spread."""
    rng = np.random.default_rng(2)
    obs = np.column_stack([np.zeros(200), rng.normal(4.0, 0.5, 200)])
    sim = np.column_stack([np.zeros(3000), rng.normal(4.0, 0.5, 3000)])
    ll = kde_log_likelihood(obs, sim, 1, bootstrap=False, resolution=(0.1, 0.05))[0]
    # the height factor of the density is about the kernel's N(0; 0, 0.1), log 3.99 = 1.38 (the energy
    # factor differs a little: a 1-D bandwidth); a spike of 4 x zero spread gave it about log(0.01 x 10^4)
    height_factor = -0.5 * np.log(2 * np.pi * 0.1 ** 2)
    energy = kde_log_likelihood(obs[:, 1:], sim[:, 1:], 1, bootstrap=False, resolution=(0.05,))[0]
    assert np.max(ll - energy) < height_factor + 0.5


def test_the_parametric_interval_re_fits_recording_sets_simulated_at_the_estimate():
    """A mean shift ``theta`` recorded by 60 values: each of the 39 sets simulated at the estimate
    is re-fitted on the same evaluated values, and the basic interval ``[2e - q97.5, 2e - q2.5]``
    is about +-1.96 / sqrt(60) wide and holds the truth about 95 % of the time; fewer than 19 sets
    give none."""
    from types import SimpleNamespace

    from rockpipe.diagnose.core import Diagnosis, GridFit, Modelled

    comps = [Component("x", "all")]
    level = SimpleNamespace(features=lambda s: s)
    grid = np.linspace(-1.0, 1.0, 21)
    base = np.random.default_rng(0).normal(0.0, 1.0, 4000)
    grid_s = [{("x", "all"): base + g} for g in grid]          # common random numbers along the grid
    rng = np.random.default_rng(3)
    truth, held, widths = 0.2, 0, []
    for _ in range(40):
        obs = {("x", "all"): rng.normal(truth, 1.0, 60)}
        chi2 = [chi2_discrepancy(obs, s, comps) for s in grid_s]
        est = profile_estimate(grid, chi2, (-1.0, 1.0))
        sets = [{("x", "all"): rng.normal(est["estimate"], 1.0, 60)} for _ in range(39)]
        fit = GridFit(values=grid, chi2=chi2, samples=grid_s, realisation=[None] * len(grid))
        m = Modelled({"estimate": est}, None, None, None, est["chi2_min"], fit, {}, None, sets)
        iv = Diagnosis(level)._parametric_interval(m, comps, (-1.0, 1.0))
        assert iv["sets"] == 39 and iv["low"] < est["estimate"] < iv["high"]
        held += iv["low"] <= truth <= iv["high"]
        widths.append(iv["high"] - iv["low"])
    assert held >= 34, held
    assert 0.3 < np.median(widths) < 0.7, np.median(widths)       # 2 x 1.96 / sqrt(60) = 0.51
    m.replicates = sets[:10]
    assert Diagnosis(level)._parametric_interval(m, comps, (-1.0, 1.0)) is None


def test_components_with_a_recording_resolution_are_checked_at_it():
    """Stops 2 cm off the simulated spike (a point release on a smooth slope) are a mismatch only
    below the recording resolution; at 0.5 m they are consistent, and a 2 m shift is still found.
    The reported means stay the raw ones."""
    rng = np.random.default_rng(4)
    sim = {("runout", "release 3"): 138.19 + rng.normal(0.0, 0.05, 800)}
    near = {("runout", "release 3"): 138.17 + rng.normal(0.0, 0.02, 80)}
    far = {("runout", "release 3"): 136.19 + rng.normal(0.0, 0.05, 80)}
    raw = [Component("runout", "release 3")]
    at = [Component("runout", "release 3", resolution=0.5)]
    assert compare_components(near, sim, raw)["significant"].all()
    checked = compare_components(near, sim, at)
    assert not checked["significant"].any()
    assert checked["mean_obs"].iloc[0] == pytest.approx(near[("runout", "release 3")].mean())
    assert compare_components(far, sim, at)["significant"].all()
    # the recording error is drawn from a fixed seed: the same check gives the same answer
    assert compare_components(near, sim, at)["p"].iloc[0] == checked["p"].iloc[0]


def test_omnibus_test_holds_its_level_where_the_plain_chi_square_does_not():
    """32 correlated components (4 common factors, as strata and quantities share impacts): under the model
    the omnibus test rejects at about its level, the chi-square of 32 degrees of freedom 3-4 times too
    often; a small shift of every component, none beyond |z| 3, is rejected."""
    from scipy import stats

    from rockpipe.diagnose.locate import omnibus_test
    rng = np.random.default_rng(11)
    a = rng.standard_normal((32, 4))
    cov = a @ a.T + np.diag(rng.uniform(0.3, 1.0, 32))
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    z = rng.standard_normal((3000, 32)) @ np.linalg.cholesky(corr).T
    p = np.array([omnibus_test(zi, corr)["p"] for zi in z])
    assert 0.035 < (p < 0.05).mean() < 0.075 and (p < 0.01).mean() < 0.02
    assert (stats.chi2.sf((z ** 2).sum(1), 32) < 0.05).mean() > 0.12
    assert omnibus_test(z[0], corr)["df"] < 10                    # far fewer independent checks than 32
    shifted = np.full(32, 2.0) * np.sign(a[:, 0]) + 0.3 * z[0]  # every component a little off, the same way
    assert np.abs(shifted).max() < 3.0 and omnibus_test(shifted, np.eye(32))["p"] < 1e-6
    independent = omnibus_test(np.full(4, 1.5), np.eye(4))
    assert independent["df"] == pytest.approx(4.0) and independent["p"] == pytest.approx(stats.chi2.sf(9.0, 4))
    with pytest.raises(InputError, match="correlation"):
        omnibus_test(np.zeros(3), np.eye(4))


def test_a_consistent_verdict_says_when_the_checks_disagree_together():
    from types import SimpleNamespace

    from rockpipe.diagnose.report import summary_text
    r = SimpleNamespace(verdict="consistent", mismatch=[], level="impact", calibration=None,
                        fit_before={"n_components": 42, "chi2": 159.7,
                                    "omnibus": {"statistic": 75.7, "df": 9.1, "scale": 3.5, "p": 0.0031,
                                                "n_components": 32}})
    text = summary_text(r)
    assert "none of the 42 stratified checks disagrees" in text and "Together, though, the 32 checks" in text
    r.fit_before["omnibus"]["p"] = 0.4
    assert "Together they agree too (omnibus p 0.4" in summary_text(r)
    del r.fit_before["omnibus"]                                   # a level without it (trajectory)
    assert "Together" not in summary_text(r)


def test_the_report_text_has_no_artefacts():
    """A dimensionless parameter is written without a '-' unit (it read as a minus), a Pareto k that
    arviz cannot estimate from 20 draws is said to be so (not 'inf'), and the set-up is a table of
    dotted keys with seeds written as identifiers."""
    from types import SimpleNamespace

    from rockpipe.diagnose.report import _pareto_text, setup_items, summary_text

    def result(units, estimate):
        top = {"quantity": "speed", "where": "line L60", "mean_observed": 6.0, "mean_simulated": 9.8,
               "effect_size": -1.7, "evidence": {"q": 1e-9}}
        return SimpleNamespace(
            verdict="missing_physics", mismatch=[top], mechanism={"name": "zone_dissipation", "location": "zone 1"},
            parameters={"name": "factor", "units": units, "estimate": estimate, "low": 0.9 * estimate,
                        "high": 1.1 * estimate, "baseline": 0.0},
            fit_before={"n_components": 53, "chi2": 3622.6}, fit_after={"n_significant": 0, "chi2": 42.6,
                                                                          "loo": {"elpd_diff": 571.9, "dse": 27.8}})
    assert "factor = 0.351 (95 % interval" in summary_text(result("-", 0.351))
    underflow = result("-", 0.351)
    underflow.mismatch[0]["evidence"]["q"] = 0.0
    assert "q < 1e-300" in summary_text(underflow) and "q = 0" not in summary_text(underflow)
    # a directional test (impact level) is counted, but the lead is the strongest recorded quantity
    r = result("-", 0.142)
    r.mismatch.insert(0, {"quantity": "signature", "where": "grain_shape 3.85", "mean_observed": -9.3,
                          "mean_simulated": -22.3, "effect_size": 0.85, "evidence": {"q": 1e-15}})
    r.mechanism = {"name": "contact_damping", "location": "everywhere"}
    text = summary_text(r)
    assert "(1 of them directional tests along candidate signatures)" in text
    assert "the strongest on a recorded quantity is speed (line L60)" in text
    assert "explained by contact_damping (everywhere):" in text and "at everywhere" not in text
    # only a directional test disagrees (seed 53 case 0): no recorded quantity is named as the strongest
    r.mismatch = r.mismatch[:1]
    text = summary_text(r)
    assert text.startswith("1 of the 53 stratified checks disagrees, a directional test along")
    assert "along the signature of grain_shape 3.85" in text and "recorded quantity is" not in text
    assert "factor = 672 stems/ha (95 % interval" in summary_text(result("stems/ha", 672.0))
    assert "not estimable" in _pareto_text({"pareto_k_max_baseline": None, "pareto_k_max_fitted": float("inf")})
    assert _pareto_text({"pareto_k_max_baseline": 0.31, "pareto_k_max_fitted": 0.52}) == \
        "max Pareto k 0.31 (baseline) / 0.52 (fitted)"
    rows = dict(setup_items({"scenario": "s.toml", "bands": [[0.0, 53.0], [27.0, 80.0]], "mechanisms_unavailable": {},
                             "soil": {"porosity": 0.165}, "goodness_of_fit_roughness_seed": 777000}))
    assert rows == {"scenario": "s.toml", "bands": "[0.0, 53.0], [27.0, 80.0]", "mechanisms_unavailable": "-",
                    "soil.porosity": 0.165, "goodness_of_fit_roughness_seed": "777000"}


def test_the_kernel_threads_change_no_sample(slope):
    """A level's samples are the same with 1 and 2 kernel threads (one random stream per boulder), and
    a thread count below 1 is refused with the parameter named."""
    from rockpipe.diagnose.trajectory import TrajectoryLevel
    from rockpipe.errors import InputError
    path, level, _ = slope
    two = TrajectoryLevel(path, n_boulders=300, mechanisms=["zone_dissipation"], workers=2)
    one = TrajectoryLevel(path, n_boulders=300, mechanisms=["zone_dissipation"], workers=1)
    zone = one.candidates()[0]
    for cand, value in ((None, None), (zone, 0.4)):
        a, b = one.simulate(cand, value, 3), two.simulate(cand, value, 3)
        assert a.stops.equals(b.stops) and a.lines.equals(b.lines)
    with pytest.raises(InputError, match="workers"):
        TrajectoryLevel(path, n_boulders=300, workers=0)


@pytest.mark.parametrize("module", ["fit", "locate", "report", "impact", "impact_sim", "trajectory"])
def test_the_diagnose_examples_run(module):
    """The docstring examples of rockpipe.diagnose are part of the suite (an example printed 0.0 where
    the function returned 0.83 for a session, unseen)."""
    import doctest
    import importlib
    mod = importlib.import_module(f"rockpipe.diagnose.{module}")
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0, f"{result.failed} of {result.attempted} examples failed"


def _fake_diagnosis(monkeypatch, tmp_path, function: str) -> list:
    """Replace ``rockpipe.diagnose.<function>`` by a stand-in that records its keyword arguments."""
    import rockpipe.diagnose as diagnose
    from rockpipe.diagnose.core import DiagnosisResult
    seen = []

    def fake(observed, setup, out_dir, **kw):
        seen.append(kw)
        (tmp_path / "report.json").write_text("{}")
        return DiagnosisResult("consistent", [], None, {}, [], {}, {}, report_json=tmp_path / "report.json",
                               report_html=tmp_path / "report.html")

    monkeypatch.setattr(diagnose, function, fake)
    return seen


def test_calibration_on_consistent_recordings_runs_the_simulations_the_main_path_would(monkeypatch, tmp_path):
    """Calibration mode on consistent recordings fits its candidate with the seed a diagnosis that models it
    uses (the candidate's place in the whole catalogue), so both share simulations and the cache."""
    from rockpipe.diagnose.core import Diagnosis
    seen = []
    sim = Diagnosis._sim

    def record(self, cand, value, seed, what="", fitted=False):
        if cand is not None and what.startswith("fit "):
            seen.append((cand.label, round(float(value), 6), seed))
        return sim(self, cand, value, seed, what, fitted)

    monkeypatch.setattr(Diagnosis, "_sim", record)
    label = "rolling_resistance @ everywhere"                       # not the catalogue's first candidate
    r = diagnose_impact(_toy_observed(ToySetup()), ToySetup(), tmp_path / "cal", simulator=toy_simulator,
                        progress=False, replicates=2, grid_points=3, calibrate=label)
    assert r.verdict == "consistent" and r.calibration["mechanism"] == "rolling_resistance"
    calibration = {s for lab, _, s in seen if lab == label}
    seen.clear()
    truth = ToySetup().with_mechanism("rolling_resistance", 0.6)
    r = diagnose_impact(_toy_observed(truth), ToySetup(), tmp_path / "main", simulator=toy_simulator,
                        progress=False, replicates=2, grid_points=3, top_candidates=2)
    assert r.verdict == "missing_physics"
    main = {s for lab, _, s in seen if lab == label}
    assert len(calibration) == 1 and calibration == main, (calibration, main)


def test_impact_cli_passes_calibrate(monkeypatch, tmp_path):
    """``rockpipe diagnose impact --calibrate`` asks the diagnosis for calibration mode (off without it)."""
    from rockpipe.cli import main
    seen = _fake_diagnosis(monkeypatch, tmp_path, "diagnose_impact")
    for extra in ([], ["--calibrate"]):
        assert main(["diagnose", "impact", "--observed", "o.csv", "--setup", "s.toml", "--out", str(tmp_path),
                     "--mechanisms", "porosity", "--quiet", "--json"] + extra) == 0
    assert [kw["calibrate"] for kw in seen] == [False, True]


def test_trajectory_cli_calibrates_the_one_candidate_or_the_one_at_a_location(monkeypatch, tmp_path):
    """``rockpipe diagnose trajectory --calibrate [LOCATION]``: off without it, the one candidate with it alone,
    the candidate at LOCATION with a location."""
    from rockpipe.cli import main
    seen = _fake_diagnosis(monkeypatch, tmp_path, "diagnose_trajectory")
    for extra in ([], ["--calibrate"], ["--calibrate", "zone 2"]):
        assert main(["diagnose", "trajectory", "--observed", "o.csv", "--scenario", "s.toml", "--out", str(tmp_path),
                     "--mechanisms", "zone_dissipation", "--quiet", "--json"] + extra) == 0
    assert [kw["calibrate"] for kw in seen] == [False, True, "zone 2"]


def test_calibration_mode_picks_a_located_candidate_by_label_or_location():
    """A mechanism located by zone has one candidate per zone: calibration takes the one named, and says
    which exist when the name matches none or several."""
    from types import SimpleNamespace

    from rockpipe.diagnose.core import Diagnosis
    from rockpipe.diagnose.name import Candidate
    cands = [Candidate(m, loc, "p", "-", 1.0, (0.0, 1.0), (), "") for m in ("zone_dissipation", "forest")
             for loc in ("zone 1", "zone 2")]
    level = SimpleNamespace(candidates=lambda: cands)
    d = Diagnosis(level, calibrate="forest @ zone 2")
    assert d.calibrate and d._calibrated is cands[3]
    assert not Diagnosis(level).calibrate
    for bad in ("zone 2", "zone 3", True):          # two candidates at zone 2; none at zone 3; four in all
        with pytest.raises(InputError, match="calibrate.*zone_dissipation @ zone 1, zone_dissipation @ zone 2"):
            Diagnosis(level, calibrate=bad)
    assert Diagnosis(SimpleNamespace(candidates=lambda: cands[:2]), calibrate="zone 1")._calibrated is cands[0]
    with pytest.raises(InputError, match="calibrate"):
        Diagnosis(level, calibrate=1.5)

