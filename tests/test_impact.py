"""Boulder impacts on a sample (engine needed)."""

import json
import math

import numpy as np
import pytest

from rockpipe.cli import main
from rockpipe.dem.impact import analyse_trajectory, load_impact, run_impact, start_position
from rockpipe.dem.settings import ContactLaw, ImpactSettings
from rockpipe.errors import InputError


@pytest.fixture(scope="module")
def first_impact(disc_sample, engine, tmp_path_factory):
    folder = tmp_path_factory.mktemp("impact")
    settings = ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=4)
    return settings, folder, run_impact(disc_sample, settings, folder, engine=engine)


def test_impact_records_incident_and_reflected_vectors(first_impact, disc_sample):
    settings, _, r = first_impact
    radius = disc_sample.settings.mean_radius
    assert r.v_in == pytest.approx((5.0, -10 * math.cos(math.radians(30)), radius * 3.0))
    assert r.status == "ok"
    assert r.v_re[1] > 0  # it bounced
    energy_in = np.dot(r.v_in[:2], r.v_in[:2]) + 0.5 * r.v_in[2] ** 2
    energy_re = np.dot(r.v_re[:2], r.v_re[:2]) + 0.5 * r.v_re[2] ** 2
    assert energy_re < energy_in  # friction dissipates, nothing creates energy
    assert 2e-4 < r.contact_duration < 0.05
    assert 0 < r.penetration < radius
    assert r.n_contact_phases >= 1 and r.max_contacts >= 1


def test_same_inputs_same_numbers_bit_for_bit(first_impact, disc_sample, engine, tmp_path):
    settings, _, r = first_impact
    again = run_impact(disc_sample, settings, tmp_path, engine=engine)
    assert again.v_re == r.v_re and again.contact_duration == r.contact_duration


def test_run_folder_reparses_without_rerunning(first_impact):
    _, folder, r = first_impact
    reparsed = load_impact(folder)
    assert reparsed.v_re == r.v_re and reparsed.penetration == r.penetration
    for name in ("in.lmp", "log.lammps", "boulder.dump", "impact.json"):
        assert (folder / name).is_file()


def test_start_position_is_just_before_first_contact(disc_sample):
    bed = disc_sample.bed()
    x, radius = float(disc_sample.impact_points[3]), 0.3
    for angle in (0.0, 45.0, 75.0):
        bx, by = start_position(bed, x, radius, angle, gap=1e-3)
        clearance = np.hypot(bed["x"] - bx, bed["y"] - by) - bed["radius"] - radius
        assert 0 < clearance.min() <= 1e-3 + 1e-12
        # one gap further along the incident path the boulder touches a grain
        a = math.radians(angle)
        tx, ty = bx + 1e-3 * math.sin(a), by - 1e-3 * math.cos(a)
        touching = np.hypot(bed["x"] - tx, bed["y"] - ty) - bed["radius"] - radius
        assert touching.min() == pytest.approx(0.0, abs=1e-9)


def test_halving_the_time_step_changes_reflection_by_under_one_percent(disc_sample, engine, tmp_path):
    base = ImpactSettings(speed=15.0, angle_deg=45.0, spin=-3.0, point=7, output_every=1)
    fine = ImpactSettings(speed=15.0, angle_deg=45.0, spin=-3.0, point=7, output_every=2, timestep_scale=0.5)
    a = np.array(run_impact(disc_sample, base, tmp_path / "a", engine=engine).v_re)
    b = np.array(run_impact(disc_sample, fine, tmp_path / "b", engine=engine).v_re)
    assert np.linalg.norm(a - b) < 0.01 * np.linalg.norm(a)


def test_contact_damping_option_dissipates_more(disc_sample, engine, tmp_path, first_impact):
    settings, _, elastic = first_impact
    damped = run_impact(disc_sample, ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=4,
                                                    contact=ContactLaw(restitution=0.3)),
                        tmp_path, engine=engine)
    assert damped.v_re[1] < elastic.v_re[1]


def test_impact_on_a_clump_sample(clump_sample, engine, tmp_path):
    r = run_impact(clump_sample, ImpactSettings(speed=10.0, angle_deg=0.0, point=3), tmp_path, engine=engine)
    assert r.status in ("ok", "stuck") and r.n_contact_phases >= 1
    assert np.isfinite(r.v_re).all()


def test_clump_span_bounds_every_clump_and_sets_the_ghost_cutoff(clump_sample, tmp_path):
    """The ghost cutoff of a clump bed's impact deck reaches across its largest clump (LAMMPS refused a bed
    whose body extent exceeded the default cutoff by 2e-5 m); discs get no such line."""
    import pandas as pd

    from rockpipe.dem.impact import clump_span, impact_values
    from rockpipe.rundir import RunFolder
    two = pd.DataFrame({"mol": [1, 1, 2], "x": [0.0, 1.0, 5.0], "y": [0.0, 0.0, 0.0], "radius": [0.1, 0.2, 0.4]})
    span = clump_span(two)
    assert span >= 1.0 + 0.1 + 0.2 and span >= 0.8       # both clumps inside, the disc of mol 2 too
    bed = clump_sample.bed()
    exact = max(float((np.hypot(g["x"].to_numpy()[:, None] - g["x"].to_numpy()[None],
                                g["y"].to_numpy()[:, None] - g["y"].to_numpy()[None])
                       + g["radius"].to_numpy()[:, None] + g["radius"].to_numpy()[None]).max())
                for _, g in bed.groupby("mol"))
    values, _ = impact_values(clump_sample, ImpactSettings(point=3), RunFolder.create(tmp_path / "c"))
    cutoff = float(values["soil_integrator"].split("cutoff ")[1].split()[0])
    assert cutoff >= exact and "rigid/small" in values["soil_integrator"]


def test_impact_point_outside_the_sample_is_rejected(disc_sample, tmp_path):
    with pytest.raises(InputError, match="point"):
        run_impact(disc_sample, ImpactSettings(point=999), tmp_path)
    with pytest.raises(InputError, match="x = -1.0"):
        run_impact(disc_sample, ImpactSettings(x=-1.0), tmp_path)


def test_analysis_reports_a_boulder_that_never_leaves():
    import pandas as pd

    track = pd.DataFrame({"timestep": [0, 1, 2], "x": [0.0] * 3, "y": [1.0, 0.99, 0.98],
                          "vx": [1.0] * 3, "vy": [-1.0, -0.5, -0.4], "omegaz": [0.0] * 3,
                          "c_n_contacts": [0, 1, 1]})
    result = analyse_trajectory(track, 0.3, 1e-3, halted=False)
    assert result["status"] == "stuck" and result["v_re"][1] == -0.4


def test_an_empty_boulder_dump_is_an_engine_error_naming_the_file(tmp_path):
    """Frames without the boulder (no atom rows) used to end in an IndexError; no engine needed."""
    from rockpipe.dem.impact import DUMP_FILE, RESULT_FILE
    from rockpipe.errors import EngineError
    from rockpipe.parsing import read_dump

    frame = ("ITEM: TIMESTEP\n{}\nITEM: NUMBER OF ATOMS\n0\nITEM: BOX BOUNDS pp pp pp\n0 1\n0 1\n0 1\n"
             "ITEM: ATOMS id x y vx vy omegaz c_n_contacts\n")
    dump = tmp_path / DUMP_FILE
    dump.write_text(frame.format(0) + frame.format(100))
    track = read_dump(dump)
    assert track.empty
    with pytest.raises(EngineError, match=r"has no rows: expected one row of the boulder") as info:
        analyse_trajectory(track, 0.3, 1e-3, halted=True, dump=dump)
    assert f"boulder dump {dump} has no rows" in str(info.value) and info.value.folder == tmp_path
    with pytest.raises(EngineError, match="^the boulder dump has no rows"):
        analyse_trajectory(track, 0.3, 1e-3, halted=True)
    # the same through load_impact, which re-parses a run folder
    (tmp_path / "log.lammps").write_text("ROCKPIPE halted 1\nROCKPIPE final_step 100\n")
    (tmp_path / RESULT_FILE).write_text(json.dumps({"metadata": {"settings": ImpactSettings().to_dict()},
                                                    "radius": 0.3, "x": 1.0, "timestep": 1e-5}))
    with pytest.raises(EngineError, match=f"boulder dump {dump} has no rows"):
        load_impact(tmp_path)


# -- command line -----------------------------------------------------------

def test_cli_impact_json(disc_sample, capsys, tmp_path):
    code = main(["dem", "impact", str(disc_sample.folder), "--speed", "5", "--angle", "15",
                 "--point", "2", "--out", str(tmp_path), "--json"])
    assert code == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["status"] == "ok" and len(payload["v_re"]) == 3
    assert payload["metadata"]["engine"] == "lammps-python"


@pytest.mark.parametrize("argv, words", [
    (["--angle", "95"], ["angle_deg", "[0.0, 90.0)"]),
    (["--radius-ratio", "7"], ["radius_ratio", "[0.5, 5.0]"]),
    (["--speed", "-3"], ["speed", "(0.0, 200.0]"]),
])
def test_cli_bad_input_is_one_clear_line(disc_sample, capsys, argv, words, tmp_path):
    code = main(["dem", "impact", str(disc_sample.folder), "--out", str(tmp_path), *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err and err.startswith("rockpipe: error:")
    for word in words:
        assert word in err


def test_cli_missing_sample_folder(capsys, tmp_path):
    assert main(["dem", "impact", str(tmp_path / "nothing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_finished_impact_has_bounced_upwards(disc_sample, engine, tmp_path):
    """A boulder knocked sideways and down into a hollow is not done yet.

    Status ``ok`` means it left the soil moving up; before the deck waited
    for upward motion, a quarter of the slow normal impacts on the demo bed
    ended in free fall with v_y < 0.
    """
    for point in range(0, 20, 2):
        r = run_impact(disc_sample, ImpactSettings(speed=5.0, angle_deg=0.0, point=point),
                       tmp_path / f"p{point}", engine=engine)
        assert r.status != "ok" or r.v_re[1] > 0, (point, r.v_re)


def test_bedrock_grains_stay_put_during_an_impact(disc_sample, engine, tmp_path):
    """Frozen grains (type 3, with_bedrock) are never integrated; the layer above moves."""
    from rockpipe.dem.impact import impact_values
    from rockpipe.dem.sample import with_bedrock
    from rockpipe.engine.inprocess import new_instance
    from rockpipe.rundir import RunFolder
    from rockpipe.templates import render

    sample = with_bedrock(disc_sample, 2.0, tmp_path / "rock")
    bed = sample.bed().set_index("id")
    run = RunFolder.create(tmp_path / "impact")
    values, _ = impact_values(sample, ImpactSettings(speed=20.0, angle_deg=0.0, point=4), run)
    lmp = new_instance(run.log)
    try:
        lmp.commands_string(render("impact.lmp", values))
        n = lmp.extract_global("nlocal")
        ids = np.array(lmp.numpy.extract_atom("id")[:n])
        types = np.array(lmp.numpy.extract_atom("type")[:n])
        xy = np.array(lmp.numpy.extract_atom("x")[:n])[:, :2]
    finally:
        lmp.close()
    soil = types != 2
    moved = np.hypot(*(xy[soil] - bed.loc[ids[soil], ["x", "y"]].to_numpy()).T)
    frozen = types[soil] == 3
    assert frozen.sum() == sample.metadata["n_frozen_grains"] > 0
    assert moved[frozen].max() == 0.0
    assert moved[~frozen].max() > 1e-4  # the boulder did push the granular layer
