"""Impact campaigns: config, persistent worker, database, resumable runs."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from rockpipe.campaign import database
from rockpipe.campaign.config import (DEFAULT_ANGLES, DEFAULT_SPEEDS, DEFAULT_SPINS, CampaignConfig,
                                      load_config)
from rockpipe.errors import EngineError, InputError


def _config(sample_folder, **sections) -> dict:
    data = {"samples": {"folders": [str(sample_folder)]}}
    data.update(sections)
    return data


# -- config -------------------------------------------------------------------
def test_config_defaults_are_the_papers_table_2(disc_sample):
    config = CampaignConfig.from_dict(_config(disc_sample.folder))
    assert config.speeds == DEFAULT_SPEEDS == (5.0, 10.0, 15.0, 20.0, 25.0)
    assert config.angles_deg == DEFAULT_ANGLES == (0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
    assert config.spins == DEFAULT_SPINS == (-6.0, -3.0, 0.0, 3.0, 6.0)
    assert config.radius_ratios == (1.0,) and config.n_points is None and config.engine == "auto"
    assert len(config.speeds) * len(config.angles_deg) * len(config.spins) * 100 == 15_000


def test_config_from_toml_file_with_relative_folder(disc_sample, tmp_path):
    path = tmp_path / "c.toml"
    rel = os.path.relpath(disc_sample.folder, tmp_path)
    path.write_text(f'[campaign]\nworkers = 2\nchunk_size = 7\n[samples]\nfolders = ["{rel}"]\n'
                    '[grid]\nradius_ratios = [1.0, 2.5]\nspin = [0.0]\n[contact]\nfriction_deg = 20.0\n')
    config = load_config(path)
    assert config.samples[0].folder == Path(disc_sample.folder).resolve()
    assert config.workers == 2 and config.chunk_size == 7 and config.radius_ratios == (1.0, 2.5)
    assert config.contact.friction_deg == 20.0


@pytest.mark.parametrize("sections, key", [
    ({"grid": {"angle_deg": [0.0, 15.0, 95.0]}}, "grid.angle_deg[2]"),
    ({"grid": {"speed": [10.0, -1.0]}}, "grid.speed[1]"),
    ({"grid": {"spin": ["fast"]}}, "grid.spin[0]"),
    ({"grid": {"radius_ratios": [1.0, 7.0]}}, "grid.radius_ratios[1]"),
    ({"grid": {"omega": [1.0]}}, "grid.omega"),
    ({"grid": {"speed": []}}, "grid.speed"),
    ({"campaign": {"workers": -1}}, "campaign.workers"),
    ({"campaign": {"chunk_size": 0}}, "campaign.chunk_size"),
    ({"campaign": {"engine": "gpu"}}, "campaign.engine"),
    ({"campaign": {"colour": "red"}}, "campaign.colour"),
    ({"impact": {"max_time": -1.0}}, "impact.max_time"),
    ({"impact": {"speed": 3.0}}, "impact.speed"),
    ({"contact": {"friction_deg": 95.0}}, "contact.friction_deg"),
    ({"contact": {"rolling": {"stifness": 1.0}}}, "contact.rolling.stifness"),
    ({"extra": {}}, "extra"),
])
def test_config_errors_name_the_dotted_key(disc_sample, sections, key):
    with pytest.raises(InputError) as info:
        CampaignConfig.from_dict(_config(disc_sample.folder, **sections))
    assert info.value.parameter == key


@pytest.mark.parametrize("samples, key", [
    ({}, "samples"),
    ({"folders": ["/no/such/sample"]}, "samples.folders[0]"),
    ({"seeds": [1, -2]}, "samples.seeds[1]"),
    ({"seeds": [1], "settings": {"width_ratio": 3.0}}, "samples.settings.width_ratio"),
    ({"seeds": [1], "settings": {"sed": 3}}, "samples.settings.sed"),
    ({"seeds": [1], "folders": ["x"]}, "samples"),
])
def test_config_sample_errors(samples, key):
    with pytest.raises(InputError) as info:
        CampaignConfig.from_dict({"samples": samples} if samples else {})
    assert info.value.parameter == key


@pytest.mark.parametrize("data, message", [
    ({"grid": {"speed": [10.0, 0.0]}}, "grid.speed[1] = 0.0 is not allowed: expected a number in (0.0, 200.0] [m/s]"),
    ({"grid": {"angle_deg": [90]}}, "grid.angle_deg[0] = 90 is not allowed: expected a number in [0.0, 90.0) [deg]"),
    ({"grid": {"spin": [True]}}, "grid.spin[0] = True is not allowed: expected a number in [-1000.0, 1000.0] [rad/s]"),
    ({"grid": {"radius_ratios": [0.4]}},
     "grid.radius_ratios[0] = 0.4 is not allowed: expected a number in [0.5, 5.0] (R_b/R_m)"),
    ({"campaign": {"workers": -1}},
     "campaign.workers = -1 is not allowed: expected an integer >= 0 (0: one worker process per core)"),
    ({"campaign": {"chunk_size": 2.0}}, "campaign.chunk_size = 2.0 is not allowed: expected an integer >= 1"),
    ({"samples": {"seeds": [1, "2"]}}, "samples.seeds[1] = '2' is not allowed: expected an integer >= 0"),
])
def test_config_range_errors_say_the_key_the_value_and_the_range(data, message):
    data = {"samples": {"seeds": [1]}, **data}
    with pytest.raises(InputError) as info:
        CampaignConfig.from_dict(data)
    assert str(info.value) == message


def test_config_seeds_make_sample_specs():
    config = load_config('[samples]\nseeds = [3, 4]\nimpact_points = 10\n'
                         '[samples.settings]\nwidth_ratio = 40.0\n', text=True)
    assert config.seeds == [3, 4] and [s.sample_id for s in config.samples] == ["seed3", "seed4"]
    assert config.samples[0].settings.width_ratio == 40.0 and config.samples[1].impact_points == 10


def test_bad_toml_is_an_input_error():
    with pytest.raises(InputError):
        load_config("[grid\nspeed = 1", text=True)


# -- persistent worker ------------------------------------------------------------
def test_worker_equals_run_impact_bit_for_bit(disc_sample, engine, tmp_path):
    from rockpipe.campaign.worker import ImpactWorker
    from rockpipe.dem.impact import run_impact
    from rockpipe.dem.settings import ImpactSettings

    cases = [ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=4),
             ImpactSettings(speed=25.0, angle_deg=0.0, spin=0.0, point=1),
             ImpactSettings(speed=5.0, angle_deg=75.0, spin=-6.0, point=10),
             ImpactSettings(radius_ratio=2.5, speed=15.0, angle_deg=45.0, spin=6.0, point=19),
             ImpactSettings(speed=10.0, angle_deg=30.0, spin=3.0, point=4)]  # again, after others
    reference = [run_impact(disc_sample, s, tmp_path / f"ref{i}", engine=engine) for i, s in enumerate(cases)]
    with ImpactWorker(disc_sample) as worker:
        assert worker.persistent
        got = [worker.run(s) for s in cases]
    for r, g in zip(reference, got):
        assert g.status == r.status == "ok"
        assert g.v_re == r.v_re  # bit for bit
        assert (g.contact_duration, g.penetration, g.n_contact_phases, g.max_contacts, g.steps, g.x) == \
               (r.contact_duration, r.penetration, r.n_contact_phases, r.max_contacts, r.steps, r.x)


# -- database -----------------------------------------------------------------------
def _rows(n, status="ok", shift=0.0):
    return [{"config_id": "s/Rb1", "sample_id": "s", "point": i, "x": 1.0 + i, "V": 10.0, "alpha": 30.0,
             "omega": 0.0, "vx_in": 5.0, "vy_in": -8.66, "Rw_in": 0.0, "vx_re": 1.0 + shift,
             "vy_re": 2.0, "Rw_re": -0.5, "contact_duration": 1e-3, "penetration": 0.01,
             "n_contact_phases": 1, "max_contacts": 3, "status": status,
             "reason": "" if status == "ok" else "why"} for i in range(n)]


def test_database_round_trip_with_dtypes_and_dedup(tmp_path):
    database.write_part(tmp_path, _rows(3), "a")
    time.sleep(0.01)
    database.write_part(tmp_path, _rows(5, shift=1.0), "b")  # points 0-2 again: deduplicated
    database.write_part(tmp_path, [], "empty")
    (tmp_path / "parts" / ".tmp-crashed-1.parquet").write_bytes(b"half written")  # ignored
    table = database.load_database(tmp_path)
    assert len(table) == 5 and list(table["point"]) == [0, 1, 2, 3, 4]
    assert {c: str(t) for c, t in table.dtypes.items()} == database.COLUMNS
    assert set(database.UNITS) == set(database.COLUMNS)
    assert (table["vx_re"] == 2.0).all()  # the last written part wins
    assert database.load_database(tmp_path / "nothing").dtypes.to_dict() == table.dtypes.to_dict()


def test_failed_and_stuck_impacts_become_rows(disc_sample, engine, tmp_path):
    from rockpipe.campaign import run as campaign_run
    from rockpipe.dem.settings import ContactLaw

    task = {"config_id": "x/Rb1", "sample_id": "x", "sample_folder": str(disc_sample.folder),
            "points_x": [float(p) for p in disc_sample.impact_points], "radius_ratio": 1.0,
            "impacts": [(0, 10.0, 0.0, 0.0), (1, 10.0, 30.0, 3.0)], "impact": {"max_time": 5e-4},
            "contact": ContactLaw().to_dict(), "engine": "persistent", "out_dir": str(tmp_path),
            "part_name": "stuck", "chunk": 0}
    campaign_run.run_chunk(task)

    class Failing:
        persistent = True

        def run(self, settings):
            raise EngineError("LAMMPS failed: boom")

    campaign_run._WORKERS[("failing", "persistent")] = Failing()
    try:
        campaign_run.run_chunk({**task, "sample_folder": "failing", "config_id": "y/Rb1", "part_name": "f"})
    finally:
        del campaign_run._WORKERS[("failing", "persistent")]
    table = database.load_database(tmp_path)
    stuck = table[table["config_id"] == "x/Rb1"]
    assert list(stuck["status"]) == ["stuck", "stuck"] and stuck["reason"].str.contains("max_time").all()
    failed = table[table["config_id"] == "y/Rb1"]
    assert list(failed["status"]) == ["error", "error"]
    assert failed["reason"].str.contains("boom").all() and failed["vx_re"].isna().all()


# -- resumable runs -------------------------------------------------------------------
CAMPAIGN_TOML = """
[campaign]
chunk_size = 2
workers = 1
n_points = 4
[samples]
folders = ["{folder}"]
[grid]
speed = [10.0, 20.0]
angle_deg = [0.0, 30.0, 60.0]
spin = [-3.0, 3.0]
"""


def test_campaign_resumes_after_sigkill(disc_sample, engine, tmp_path):
    from rockpipe.campaign.run import run_campaign

    config = tmp_path / "campaign.toml"
    config.write_text(CAMPAIGN_TOML.format(folder=disc_sample.folder))
    n_total, n_chunks = 4 * 2 * 3 * 2, 24
    killed = tmp_path / "killed"
    command = [sys.executable, "-m", "rockpipe.campaign", str(config), str(killed), "--quiet"]
    proc = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    parts = killed / "parts"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if parts.is_dir() and len(list(parts.glob("part-*.parquet"))) >= 3:
            break
        time.sleep(0.005)
    assert proc.poll() is None, proc.stderr.read().decode()
    os.killpg(proc.pid, signal.SIGKILL)  # the campaign and its pool workers
    proc.wait()
    proc.stderr.close()
    n_parts = len(list(parts.glob("part-*.parquet")))
    partial = database.load_database(killed)
    assert 0 < len(partial) < n_total and n_parts < n_chunks  # killed mid-way

    summary = run_campaign(config, killed, progress=False)
    assert summary["n_skipped"] == len(partial) and summary["n_run"] == n_total - len(partial)
    resumed = database.load_database(killed)
    straight = tmp_path / "straight"
    summary2 = run_campaign(config, straight, progress=False)
    expected = database.load_database(straight)
    assert len(resumed) == n_total and not resumed.duplicated(database.KEY).any()
    pd.testing.assert_frame_equal(resumed, expected)
    assert summary["counts"] == summary2["counts"] and sum(summary["counts"].values()) == n_total
    per = summary["per_config"]
    assert list(per.index) == [f"{Path(disc_sample.folder).name}/Rb1"]
    assert per["n"].iloc[0] == n_total and math.isfinite(per["vy_re_mean"].iloc[0])
    meta = database.read_metadata(killed)
    assert meta["rockpipe_version"] and meta["engine_version"].startswith("LAMMPS")
    assert meta["samples"][Path(disc_sample.folder).name]["porosity"] == disc_sample.porosity
    assert meta["units"]["vx_re"] == "m/s" and len(meta["deck_sha256"]) == 64


def _relabelled_as_clumps(disc_sample, folder):
    """A copy of the disc sample that claims to be made of clumps (cheap stand-in)."""
    import json
    import shutil

    from rockpipe.dem.sample import Sample

    shutil.copytree(disc_sample.folder, folder)
    meta = json.loads((folder / "sample.json").read_text())
    meta["settings"]["grain_shape"] = "clump"
    (folder / "sample.json").write_text(json.dumps(meta))
    return Sample.load(folder)


def test_clump_like_samples_use_the_fresh_instance_fallback(disc_sample, tmp_path, monkeypatch):
    from rockpipe.campaign import worker as worker_module
    from rockpipe.dem.settings import ImpactSettings

    sample = _relabelled_as_clumps(disc_sample, tmp_path / "clumpish")
    calls = []
    monkeypatch.setattr(worker_module, "run_impact",
                        lambda s, settings, folder, engine=None: calls.append((s.folder, settings)) or "done")
    settings = ImpactSettings(speed=10.0, angle_deg=15.0, spin=-3.0, point=2)
    with pytest.raises(InputError):
        worker_module.ImpactWorker(sample, persistent=True)
    with worker_module.ImpactWorker(sample) as worker:
        assert not worker.persistent
        assert worker.run(settings) == "done"
    assert calls == [(sample.folder, settings)]


@pytest.mark.slow  # generating the clump sample takes about a minute
def test_clump_samples_fall_back_to_a_fresh_instance_per_impact(clump_sample, engine, tmp_path):
    from rockpipe.campaign.worker import ImpactWorker
    from rockpipe.dem.impact import run_impact
    from rockpipe.dem.settings import ImpactSettings

    settings = ImpactSettings(speed=10.0, angle_deg=15.0, spin=-3.0, point=2)
    with pytest.raises(InputError):
        ImpactWorker(clump_sample, persistent=True)
    with ImpactWorker(clump_sample) as worker:
        assert not worker.persistent
        got = worker.run(settings)
    assert got.v_re == run_impact(clump_sample, settings, tmp_path, engine=engine).v_re


def test_cli_campaign_runs_and_resumes(disc_sample, tmp_path, capsys):
    from rockpipe.cli import main
    from rockpipe.campaign.database import load_database

    config = tmp_path / "c.toml"
    config.write_text(f'[campaign]\nn_points = 2\nworkers = 1\n[samples]\nfolders = ["{disc_sample.folder}"]\n'
                      '[grid]\nspeed = [5.0]\nangle_deg = [0.0, 45.0]\nspin = [0.0]\n')
    assert main(["dem", "campaign", str(config), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert "4 impacts in the database (4 run now" in capsys.readouterr().out
    assert main(["dem", "campaign", str(config), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert "(0 run now, 4 already done)" in capsys.readouterr().out
    assert len(load_database(tmp_path / "out")) == 4
    config.write_text(f'[grid]\nangle_deg = [0.0, 95.0]\n[samples]\nfolders = ["{disc_sample.folder}"]\n')
    assert main(["dem", "campaign", str(config), "--out", str(tmp_path / "bad")]) == 2
    assert "grid.angle_deg[1]" in capsys.readouterr().err


def test_persistent_worker_names_an_empty_boulder_dump(tmp_path, monkeypatch):
    """An impact whose dump has frames but no boulder row raises an EngineError naming the dump (no engine:
    a stand-in instance writes the dump of an empty group, as LAMMPS does when the boulder is lost)."""
    import shutil
    from types import SimpleNamespace

    from rockpipe.campaign import worker as worker_module
    from rockpipe.dem.settings import ImpactSettings
    from rockpipe.rundir import RunFolder

    empty = Path(__file__).parent / "data" / "dump_empty_group.lammpstrj"
    scratch = RunFolder.create(tmp_path / "scratch")
    dump = scratch.file(worker_module.DUMP_FILE)

    class Instance:                          # the calls run() makes on a live LAMMPS instance
        def command(self, line):
            pass

        def commands_string(self, deck):     # the impact deck: it writes the boulder's dump
            shutil.copy(empty, dump)

        def extract_global(self, name):
            return 100

        def extract_variable(self, name):
            return 1.0

    worker = worker_module.ImpactWorker.__new__(worker_module.ImpactWorker)
    worker.sample = SimpleNamespace(settings=SimpleNamespace(mean_radius=0.3), folder=tmp_path, porosity=0.2)
    worker.scratch, worker.persistent, worker._bed_table = scratch, True, None
    worker.n_impacts = worker.n_restarts = 0
    monkeypatch.setattr(worker_module, "impact_values", lambda sample, settings, run, bed: (
        {"timestep": 1e-5, "skin": 0.03, "bed_data": "bed.data", "soil_integrator": "nve/sphere"}, 1.5))
    monkeypatch.setattr(worker_module, "render", lambda template, values: f"# {template}")
    monkeypatch.setattr(worker, "_ensure_instance", lambda values: Instance(), raising=False)
    monkeypatch.setattr(worker, "_restore_bed", lambda lmp: None, raising=False)
    with pytest.raises(EngineError) as info:
        worker.run(ImpactSettings())
    assert f"boulder dump {dump} has no rows" in str(info.value)
    assert info.value.folder == dump.parent
