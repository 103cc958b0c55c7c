"""LIGGGHTS as a second DEM engine: deck rendering (pure) and cross-engine checks.

The cross-engine tests run the same impacts (same bed, same incident
conditions, same start positions) with LAMMPS and with LIGGGHTS and compare
the reflected components e_n = -v_re,y / v_in,y, v_re,x / V_in and
R_b omega_re / V_in. They skip with a reason when either engine is absent.

Tolerances (see docs/liggghts.md for the measurements behind them):

* Paired: both engines implement the same contact law (Hertz, Mindlin
  tangential stiffness with history, Coulomb friction, no damping, disc
  masses and disc inertia), so most impacts agree to about 0.5 % of V_in
  (measured: 16 of 20 within 0.05 V_in in every component, median paired
  difference 0.001-0.003 V_in). A few multi-contact impacts diverge
  (chaos: differences of 1e-12 in the force sums grow), so the paired test
  asks for a majority (>= 60 %) within 0.05 V_in and a median difference
  below 0.02 V_in, which a wrong mass, inertia, stiffness or friction
  (all tried: 5-30 % effects) fails.
* Distributions: the means over the impacts differ by less than 0.06
  V_in per component. The between-impact standard deviation is 0.14 (e_n)
  to 0.3 V_in (v_x), so a real bias of a third of it fails, while one
  chaotic outlier among 12 impacts (at most 0.4 V_in / 12 = 0.035 V_in)
  passes.
* Clump beds have their own, tighter thresholds, measured with the LAMMPS
  stop rule applied to the LIGGGHTS track: see
  :func:`assert_clump_engines_agree`.
"""

from __future__ import annotations

import math
import os
import stat

import numpy as np
import pandas as pd
import pytest

from rockpipe.dem.datafile import read_bed, write_bed
from rockpipe.dem.impact import run_impact
from rockpipe.dem.impact import DUMP_FILE
from rockpipe.dem.liggghts_impact import (LIGGGHTS_BED_FILE, LIGGGHTS_RIGID_FILE, NO_DAMPING_RESTITUTION,
                                          RIGID_COLUMNS, analyse_liggghts_dump, lammps_stop_step,
                                          liggghts_contact_values, liggghts_density,
                                          read_rigid_bodies, render_liggghts_impact, run_liggghts_impact)
from rockpipe.dem.sample import GRAVITY, Sample
from rockpipe.dem.settings import ContactLaw, ImpactSettings, RollingResistance, SampleSettings
from rockpipe.engine.liggghts import LIGGGHTS_ENV_VAR, LiggghtsEngine, find_liggghts, parse_version
from rockpipe.errors import EngineError, EngineNotFoundError, InputError
from rockpipe.rundir import RunFolder

PAIRED_TOLERANCE = 0.05   # |difference| / V_in for one impact to "agree"
PAIRED_MAJORITY = 0.6     # share of impacts that must agree
MEDIAN_TOLERANCE = 0.02   # median |difference| / V_in
MEAN_TOLERANCE = 0.06     # |difference of the means| / V_in


# ---------------------------------------------------------------- pure tests

@pytest.fixture
def flat_sample(tmp_path):
    """A hand-made disc sample (one row of grains on the floor): no engine needed."""
    settings = SampleSettings(width_ratio=30.0)
    radii = np.full(14, 0.3)
    xs = 0.3 + 0.62 * np.arange(14)
    atoms = pd.DataFrame({"id": np.arange(1, 15), "mol": np.arange(1, 15), "x": xs, "y": radii,
                          "radius": radii, "mass": 2650.0 * math.pi * radii ** 2})
    folder = tmp_path / "flat"
    folder.mkdir()
    write_bed(folder / "bed.data", atoms, (0.0, settings.width, 0.0, 2.0))
    return Sample(folder=folder, settings=settings, porosity=0.5, n_grains=14, n_discs=14, mass_ratio=1.0,
                  depth=0.6, timestep=2e-5, impact_points=np.array([3.0, 4.5, 6.0]))


def test_deck_is_in_liggghts_dialect(flat_sample, tmp_path):
    settings = ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=1)
    deck, values, x = render_liggghts_impact(flat_sample, settings, RunFolder.create(tmp_path / "run"))
    assert x == 4.5
    lines = [line.split("#")[0].split() for line in deck.splitlines()]
    commands = [tokens for tokens in lines if tokens]
    first = {tokens[0]: i for i, tokens in reversed(list(enumerate(commands)))}
    assert first["dimension"] < first["read_data"]  # read_data's 2D mass formula
    assert ["dimension", "2"] in commands and ["hard_particles", "yes"] in commands
    assert ["pair_style", "gran", "model", "hertz", "tangential", "history"] in commands
    assert ["fix", "plane", "all", "enforce2d"] in commands
    walls = [c for c in commands if c[:1] == ["fix"] and "wall/gran" in c]
    assert [c[-2:] for c in walls] == [["xplane", "0.0"], ["xplane", "9.0"], ["yplane", "0.0"]]
    assert all(c[3:9] == ["wall/gran", "model", "hertz", "tangential", "history", "primitive"] for c in walls)
    props = {c[4]: c[5:] for c in commands if c[:1] == ["fix"] and c[3] == "property/global"}
    contact = settings.contact
    assert props["youngsModulus"] == ["peratomtype"] + [repr(contact.youngs_modulus)] * 2
    assert props["poissonsRatio"] == ["peratomtype", "0.25", "0.25"]
    assert props["coefficientRestitution"] == ["peratomtypepair", "2"] + ["1.0"] * 4
    assert props["coefficientFriction"] == ["peratomtypepair", "2"] + [repr(math.tan(math.radians(30)))] * 4
    assert not any(c[:1] == ["fix"] and "halt" in c for c in commands)  # LIGGGHTS has none
    assert ["jump", "SELF", "chunk_loop"] in commands
    assert not any(c[0] in ("set", "create_atoms", "change_box", "comm_modify") for c in commands)
    assert "ROCKPIPE_END_OF_RUN" in deck and "{{" not in deck


def test_chunks_cover_free_flight_and_max_time(flat_sample, tmp_path):
    settings = ImpactSettings(point=0, free_flight=5e-3, output_every=7, max_time=0.3)
    _, values, _ = render_liggghts_impact(flat_sample, settings, RunFolder.create(tmp_path / "run"))
    chunk = values["chunk_steps"]
    assert chunk % 7 == 0 and chunk * values["timestep"] >= 5e-3 > (chunk - 7) * values["timestep"]
    assert values["max_chunks"] * chunk * values["timestep"] >= 0.3


def test_bed_file_has_disc_masses_and_the_boulder(flat_sample, tmp_path):
    run = RunFolder.create(tmp_path / "run")
    settings = ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=1)
    render_liggghts_impact(flat_sample, settings, run)
    text = run.file(LIGGGHTS_BED_FILE).read_text()
    assert "Molecules" not in text and "Atoms\n" in text and "Velocities" in text
    atoms_block = text.split("Atoms\n\n")[1].split("\n\n")[0].splitlines()
    assert len(atoms_block) == 15
    grain = atoms_block[0].split()
    assert len(grain) == 7 and float(grain[3]) == pytest.approx(2650.0)  # m / (pi r^2)
    boulder = atoms_block[-1].split()
    assert boulder[:3] == ["15", "2", "0.6"] and float(boulder[3]) == pytest.approx(2650.0)
    velocities = text.split("Velocities\n\n")[1].splitlines()
    vx, vy = settings.incident_velocity
    last = [float(v) for v in velocities[-1].split()]
    assert last == pytest.approx([15, vx, vy, 0.0, 0.0, 0.0, 3.0])
    yhi = float(next(l for l in text.splitlines() if l.endswith("ylo yhi")).split()[1])
    assert yhi > float(boulder[5]) + 0.3  # the boulder is inside the box


def test_density_column_inverts_the_2d_formula():
    mass = np.array([10.0, 20.0])
    radius = np.array([0.2, 0.4])
    assert liggghts_density(mass, radius) * math.pi * radius ** 2 == pytest.approx(mass)


def test_contact_law_mapping():
    values = liggghts_contact_values(ContactLaw())
    assert values["restitution"] == NO_DAMPING_RESTITUTION == 1.0
    assert values["youngs_modulus"] == pytest.approx(100e9)
    assert liggghts_contact_values(ContactLaw(restitution=0.5))["restitution"] == 0.5
    with pytest.raises(InputError, match="rolling"):
        liggghts_contact_values(ContactLaw(rolling=RollingResistance()))


@pytest.fixture
def flat_clump_sample(tmp_path):
    """A hand-made clump sample: seven two-disc clumps in a row on the floor (no engine)."""
    settings = SampleSettings(grain_shape="clump", width_ratio=30.0)
    radii = np.full(14, 0.3)
    xs = 0.3 + 0.62 * np.arange(14)
    atoms = pd.DataFrame({"id": np.arange(1, 15), "mol": 1 + np.arange(14) // 2, "x": xs, "y": radii,
                          "radius": radii, "mass": 2650.0 * math.pi * radii ** 2})
    folder = tmp_path / "flat_clumps"
    folder.mkdir()
    write_bed(folder / "bed.data", atoms, (0.0, settings.width, 0.0, 2.0))
    return Sample(folder=folder, settings=settings, porosity=0.5, n_grains=7, n_discs=14, mass_ratio=1.0,
                  depth=0.6, timestep=2e-5, impact_points=np.array([3.0, 4.5, 6.0]))


def test_clump_deck_uses_fix_rigid_with_the_slab_inertia(flat_clump_sample, tmp_path):
    run = RunFolder.create(tmp_path / "run")
    deck, values, _ = render_liggghts_impact(flat_clump_sample, ImpactSettings(point=1), run)
    commands = [line.split("#")[0].split() for line in deck.splitlines()]
    commands = [c for c in commands if c]
    assert ["atom_style", "hybrid", "sphere", "molecular"] in commands
    assert ["neigh_modify", "exclude", "molecule", "all"] in commands
    assert ["fix", "move_soil", "soil", "rigid", "molecule", "infile", str(run.file(LIGGGHTS_RIGID_FILE))] \
        in commands
    assert not any("nve/sphere" in c for c in commands if c[:2] == ["fix", "move_soil"])
    # The LIGGGHTS infile: 11 columns, the LAMMPS bodies' mass, centre and slab inertia, not 2/5 m r^2.
    lammps = read_rigid_bodies(flat_clump_sample.rigid_file())
    ours = read_rigid_bodies(run.file(LIGGGHTS_RIGID_FILE))
    rows = [l.split() for l in run.file(LIGGGHTS_RIGID_FILE).read_text().splitlines()[3:]]
    assert len(rows) == 7 and all(len(r) == len(RIGID_COLUMNS) for r in rows)
    assert max(len(l) for l in run.file(LIGGGHTS_RIGID_FILE).read_text().splitlines()) < 256  # its fgets buffer
    pd.testing.assert_frame_equal(ours, lammps)
    disc_mass = 2650.0 * math.pi * 0.09
    spheres_3d = 2 * disc_mass * (0.4 * 0.09 + 0.31 ** 2)  # what LIGGGHTS would sum by itself
    assert ours["mass"].to_numpy() == pytest.approx(2 * disc_mass)
    assert not np.allclose(ours["izz"], spheres_3d, rtol=0.02)
    # The bed in the hybrid layout: id type x y z diameter density mol, 3D density formula.
    text = run.file(LIGGGHTS_BED_FILE).read_text()
    atoms = [l.split() for l in text.split("Atoms\n\n")[1].split("\n\n")[0].splitlines()]
    assert [len(a) for a in atoms] == [8] * 15
    assert [int(a[7]) for a in atoms] == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7, 0]
    assert float(atoms[0][6]) * 4.0 / 3.0 * math.pi * 0.3 ** 3 == pytest.approx(disc_mass)


def test_bedrock_stays_frozen_and_has_a_material(flat_sample, tmp_path):
    bed, box = read_bed(flat_sample.bed_file)
    bed["type"] = np.where(bed["y"] < 0, 3, 1)
    bed.loc[:3, "type"] = 3
    write_bed(flat_sample.bed_file, bed, box, n_types=3, velocities=True)
    sample = Sample(**{**flat_sample.__dict__, "_bed": None})
    deck, values, _ = render_liggghts_impact(sample, ImpactSettings(point=1), RunFolder.create(tmp_path / "run"))
    text = (tmp_path / "run" / LIGGGHTS_BED_FILE).read_text()
    assert "3 atom types" in text
    types = [int(l.split()[1]) for l in text.split("Atoms\n\n")[1].split("\n\n")[0].splitlines()]
    assert types == [3] * 4 + [1] * 10 + [2]
    commands = [line.split("#")[0].split() for line in deck.splitlines()]
    props = {c[4]: c[5:] for c in commands if c[:1] == ["fix"] and len(c) > 4 and c[3] == "property/global"}
    assert len(props["youngsModulus"]) == 1 + 3 and props["coefficientFriction"][:2] == ["peratomtypepair", "3"]
    assert len(props["coefficientFriction"]) == 2 + 9
    assert ["group", "soil", "type", "1"] in commands  # only type 1 is integrated, as in LAMMPS


def test_one_disc_clumps_are_refused_with_a_reason(flat_clump_sample, tmp_path):
    bed, box = read_bed(flat_clump_sample.bed_file)
    bed.loc[bed["id"] == 14, "mol"] = 8  # LIGGGHTS' fix rigid stops on one-atom bodies
    write_bed(flat_clump_sample.bed_file, bed, box, velocities=True)
    sample = Sample(**{**flat_clump_sample.__dict__, "_bed": None})
    with pytest.raises(InputError, match="2 discs or more"):
        render_liggghts_impact(sample, ImpactSettings(point=1), RunFolder.create(tmp_path / "run"))


def test_rigid_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.rigid"
    bad.write_text("# header\n2\n1 2.0 0 0 0 1 1 1 0 0 0\n")
    with pytest.raises(InputError, match="rigid file"):
        read_rigid_bodies(bad)


def _fake_liggghts(folder):
    exe = folder / "liggghts"
    exe.write_text("#!/bin/sh\necho 'LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0, compiled 2022-01-26)'\n")
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    return exe


def test_find_liggghts_order(tmp_path, monkeypatch):
    exe = _fake_liggghts(tmp_path)
    monkeypatch.delenv(LIGGGHTS_ENV_VAR, raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    assert find_liggghts().executable == exe.resolve()  # on the PATH
    assert find_liggghts().version == "LIGGGHTS-PUBLIC 3.8.0"
    other = tmp_path / "other"
    other.mkdir()
    env_exe = _fake_liggghts(other)
    monkeypatch.setenv(LIGGGHTS_ENV_VAR, str(env_exe))
    assert find_liggghts().executable == env_exe.resolve()  # the variable beats the PATH
    assert find_liggghts(str(exe)).executable == exe.resolve()  # the option beats both
    engine = find_liggghts()
    assert find_liggghts(engine) is engine
    assert engine.describe() == {"engine": "liggghts-exe", "engine_version": "LIGGGHTS-PUBLIC 3.8.0"}


def test_missing_liggghts_says_how_to_install(tmp_path, monkeypatch):
    monkeypatch.delenv(LIGGGHTS_ENV_VAR, raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(EngineNotFoundError, match="install-liggghts"):
        find_liggghts()
    monkeypatch.setenv(LIGGGHTS_ENV_VAR, str(tmp_path / "nowhere" / "liggghts"))
    with pytest.raises(EngineNotFoundError, match="not found"):
        find_liggghts()


def test_parse_version():
    assert parse_version("LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0, compiled x)") == "LIGGGHTS-PUBLIC 3.8.0"


# ---------------------------------------------------------- engine tests

@pytest.fixture(scope="session")
def liggghts():
    try:
        engine = find_liggghts()
        engine.version  # noqa: B018 - runs it once
        return engine
    except EngineNotFoundError as exc:
        pytest.skip(f"no LIGGGHTS engine: {exc}")


def reflected(results) -> pd.DataFrame:
    """e_n and the tangential and spin components scaled by V_in, one row per impact."""
    return pd.DataFrame([{"e_n": -r.v_re[1] / r.v_in[1], "vx": r.v_re[0] / r.speed, "spin": r.v_re[2] / r.speed,
                          "status": r.status} for r in results])


def run_both(sample, engine, liggghts, folder, settings_list):
    lmp = [run_impact(sample, s, folder / f"lammps{i}", engine=engine) for i, s in enumerate(settings_list)]
    lig = [run_liggghts_impact(sample, s, folder / f"liggghts{i}", engine=liggghts)
           for i, s in enumerate(settings_list)]
    return reflected(lmp), reflected(lig)


def assert_engines_agree(a: pd.DataFrame, b: pd.DataFrame):
    assert (a["status"] == "ok").all() and (b["status"] == "ok").all()
    diff = (a[["e_n", "vx", "spin"]] - b[["e_n", "vx", "spin"]]).abs()
    summary = pd.DataFrame({"lammps_mean": a[["e_n", "vx", "spin"]].mean(),
                            "liggghts_mean": b[["e_n", "vx", "spin"]].mean(),
                            "median_abs_diff": diff.median()})
    agreeing = float((diff.max(axis=1) <= PAIRED_TOLERANCE).mean())
    message = f"\n{summary}\nshare of impacts agreeing within {PAIRED_TOLERANCE} V_in: {agreeing:.2f}"
    assert agreeing >= PAIRED_MAJORITY, message
    assert (diff.median() <= MEDIAN_TOLERANCE).all(), message
    assert ((summary["lammps_mean"] - summary["liggghts_mean"]).abs() <= MEAN_TOLERANCE).all(), message


@pytest.mark.engine
def test_liggghts_impact_runs_and_records(disc_sample, liggghts, tmp_path):
    r = run_liggghts_impact(disc_sample, ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=4), tmp_path)
    assert r.status == "ok" and r.v_re[1] > 0 and r.n_contact_phases >= 1
    assert r.metadata["engine"] == "liggghts-exe" and r.metadata["restitution_used"] == 1.0
    for name in ("in.lmp", "log.lammps", "boulder.dump", "impact.json", LIGGGHTS_BED_FILE):
        assert (tmp_path / name).is_file()


@pytest.mark.engine
def test_same_bed_same_reflections_in_both_engines(disc_sample, engine, liggghts, tmp_path):
    settings = [ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=p) for p in range(0, 20, 2)]
    settings += [ImpactSettings(speed=10.0, angle_deg=10.0, spin=0.0, point=p) for p in (5, 15)]
    a, b = run_both(disc_sample, engine, liggghts, tmp_path, settings)
    assert_engines_agree(a, b)


@pytest.mark.slow
@pytest.mark.engine
def test_engines_agree_on_a_wider_bed_and_three_angles(engine, liggghts, tmp_path):
    from rockpipe.dem.sample import generate_sample

    sample = generate_sample(SampleSettings(width_ratio=60.0, seed=11), tmp_path / "bed", engine=engine,
                             n_points=20)
    for angle, spin in ((0.0, 0.0), (30.0, 3.0), (60.0, -5.0)):
        settings = [ImpactSettings(speed=10.0, angle_deg=angle, spin=spin, point=p) for p in range(20)]
        a, b = run_both(sample, engine, liggghts, tmp_path / f"angle{angle:g}", settings)
        assert_engines_agree(a, b)


CLUMP_PAIRED_TOLERANCE = 0.05  # the same thresholds as for discs: see the module docstring
CLUMP_MEDIAN_TOLERANCE = 0.005
CLUMP_MEAN_TOLERANCE = 0.03


def assert_clump_engines_agree(a: pd.DataFrame, b: pd.DataFrame):
    """Paired agreement on a clump bed.

    Measured on the 20 R_m clump bed (seed 3), 10 impacts each at 0, 30 and
    60 degrees: every impact within 0.05 V_in in all three components
    (largest difference 0.046 in e_n, one impact at 60 degrees with five
    contact phases), median paired difference 0.0002-0.002 V_in, means
    within 0.005 V_in. A wrong clump inertia (LIGGGHTS' own sum of 2/5 m r^2
    spheres instead of the slab inertia of bed.rigid: tried at 30 degrees)
    gave paired differences up to 0.12 V_in, medians of 0.010-0.012 V_in
    and 8 of 10 impacts within 0.05 V_in. So at least 9 impacts in ten must
    agree within 0.05 V_in, the median difference must stay below 0.005
    V_in (2.5 times the largest measured, half the wrong-inertia one), and
    the means within 0.03 V_in (one chaotic outlier of 0.3 V_in among 10).
    """
    assert (a["status"] == "ok").all() and (b["status"] == "ok").all()
    columns = ["e_n", "vx", "spin"]
    diff = (a[columns] - b[columns]).abs()
    summary = pd.DataFrame({"lammps_mean": a[columns].mean(), "liggghts_mean": b[columns].mean(),
                            "median_abs_diff": diff.median(), "max_abs_diff": diff.max()})
    agreeing = float((diff.max(axis=1) <= CLUMP_PAIRED_TOLERANCE).mean())
    message = f"\n{summary}\nshare of impacts agreeing within {CLUMP_PAIRED_TOLERANCE} V_in: {agreeing:.2f}"
    assert agreeing >= 0.9 - 1e-9, message
    assert (diff.median() <= CLUMP_MEDIAN_TOLERANCE).all(), message
    assert ((summary["lammps_mean"] - summary["liggghts_mean"]).abs() <= CLUMP_MEAN_TOLERANCE).all(), message


@pytest.mark.engine
def test_same_clump_bed_same_reflections_in_both_engines(clump_sample, engine, liggghts, tmp_path):
    """Rigid clumps (fix rigid/small in LAMMPS, fix rigid in LIGGGHTS, same slab inertia)."""
    settings = [ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=p) for p in range(10)]
    a, b = run_both(clump_sample, engine, liggghts, tmp_path, settings)
    assert_clump_engines_agree(a, b)
    log = (tmp_path / "liggghts0" / "log.lammps").read_text()
    assert f"{clump_sample.n_grains} rigid bodies with {clump_sample.n_discs} atoms" in log


@pytest.mark.slow
@pytest.mark.engine
def test_engines_agree_on_a_wider_clump_bed_and_three_angles(engine, liggghts, tmp_path):
    from rockpipe.dem.sample import generate_sample

    sample = generate_sample(SampleSettings(grain_shape="clump", width_ratio=40.0, seed=5), tmp_path / "bed",
                             engine=engine, n_points=15)
    for angle, spin in ((0.0, 0.0), (30.0, 3.0), (60.0, -5.0)):
        settings = [ImpactSettings(speed=10.0, angle_deg=angle, spin=spin, point=p) for p in range(15)]
        a, b = run_both(sample, engine, liggghts, tmp_path / f"angle{angle:g}", settings)
        assert_clump_engines_agree(a, b)


def test_lammps_stop_rule_cuts_a_late_second_contact():
    """A slow exit, then a contact LAMMPS would not have waited for: cut before it."""
    steps = np.arange(0, 60, 5)
    vy = np.array([-1.0, -0.5, 0.1, 0.3, 0.30, 0.28, 0.26, 0.24, 0.22, 0.9, 1.0, 0.98])
    contacts = np.array([0, 1, 1, 1, 0, 0, 0, 0, 0, 1, 0, 0])
    track = pd.DataFrame({"timestep": steps, "vy": vy, "c_n_contacts": contacts})
    assert lammps_stop_step(track, 5, 0.05) == 35  # 0.30 - 0.05 > 0.24 at step 35
    assert lammps_stop_step(track, 5, 0.5) is None  # never that far below the maximum
    assert lammps_stop_step(track.assign(c_n_contacts=1), 5, 0.05) is None  # always in contact


def _write_boulder_dump(path, rows):
    """A LIGGGHTS-like boulder dump: one frame per (step, row or None), None for a frame without atoms."""
    text = ""
    for step, row in rows:
        text += (f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n{0 if row is None else 1}\n"
                 "ITEM: BOX BOUNDS pp pp pp\n0 1\n0 1\n0 1\nITEM: ATOMS id x y vx vy omegaz c_n_contacts\n")
        if row is not None:
            text += " ".join(str(v) for v in (15, *row)) + "\n"
    path.write_text(text)


def test_an_empty_liggghts_dump_is_an_engine_error_naming_the_file(tmp_path):
    """No engine needed: a run folder whose boulder dump has frames but no boulder row."""
    run = RunFolder.create(tmp_path / "run")
    _write_boulder_dump(run.file(DUMP_FILE), [(0, None), (100, None)])
    with pytest.raises(EngineError, match="has no rows: expected one row of the boulder") as info:
        analyse_liggghts_dump(run, ImpactSettings(), 0.6, 1e-5, halted=True)
    assert f"boulder dump {run.file(DUMP_FILE)} has no rows" in str(info.value)
    assert info.value.folder == run.path


def test_liggghts_dump_is_cut_at_the_lammps_stop_step(tmp_path):
    """The same analysis path on a dump with rows: cut where LAMMPS would stop, before a late contact."""
    run = RunFolder.create(tmp_path / "run")
    vy = [-1.0, -0.5, 0.1, 0.3, 0.30, 0.28, 0.26, 0.24, 0.22, 0.9, 1.0, 0.98]
    contacts = [0, 1, 1, 1, 0, 0, 0, 0, 0, 1, 0, 0]
    _write_boulder_dump(run.file(DUMP_FILE), [(5 * i, (1.0, 1.0, 0.5, v, 2.0, c))
                                              for i, (v, c) in enumerate(zip(vy, contacts))])
    settings = ImpactSettings(output_every=5, free_flight=0.05 / GRAVITY)  # g t_free = 0.05 m/s
    analysis, track, stop = analyse_liggghts_dump(run, settings, 0.6, 1e-5, halted=False)
    assert stop == 35 and track["timestep"].max() == 35
    assert analysis["status"] == "ok"  # cut by the LAMMPS rule: halted
    assert analysis["v_re"] == pytest.approx((0.5, 0.3, 1.2)) and analysis["n_contact_phases"] == 1


def test_campaign_on_liggghts_records_the_engine(disc_sample, tmp_path):
    """`engine = "liggghts"` runs a small campaign and says so in campaign.json."""
    import json
    import shutil

    if shutil.which("liggghts") is None and not os.environ.get("ROCKPIPE_LIGGGHTS"):
        pytest.skip("LIGGGHTS is not installed (./run.sh install-liggghts)")
    from rockpipe.campaign.database import load_database
    from rockpipe.cli import main

    config = tmp_path / "c.toml"
    config.write_text(f'[campaign]\nengine = "liggghts"\nn_points = 2\nworkers = 1\n'
                      f'[samples]\nfolders = ["{disc_sample.folder}"]\n'
                      '[grid]\nspeed = [10.0]\nangle_deg = [30.0]\nspin = [0.0]\n')
    assert main(["dem", "campaign", str(config), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    table = load_database(tmp_path / "out")
    assert len(table) == 2 and (table["status"] == "ok").all()
    meta = json.loads((tmp_path / "out" / "campaign.json").read_text())
    assert meta["engine"] == "liggghts-exe" and "3.8" in meta["engine_version"]
