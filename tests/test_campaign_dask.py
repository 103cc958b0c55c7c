"""Campaigns on a Dask cluster (a LocalCluster of two worker processes)."""

from __future__ import annotations

import logging
import os
import shutil
import sys
import time

import pandas as pd
import pytest

from rockpipe.campaign import database
from rockpipe.errors import InputError

distributed = pytest.importorskip("distributed")
cloudpickle = pytest.importorskip("cloudpickle")
cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the helpers below run on the workers

TOML = """
[campaign]
chunk_size = {chunk}
n_points = {points}
[samples]
folders = [{folders}]
[grid]
speed = [10.0, 20.0]
angle_deg = [0.0, 30.0, 60.0]
spin = [-3.0, 3.0]
"""
N_IMPACTS = 3 * 2 * 3 * 2  # 36, in chunks of 3


def _write_config(path, folders, chunk=3, points=3):
    path.write_text(TOML.format(chunk=chunk, points=points, folders=", ".join(f'"{f}"' for f in folders)))
    return path


@pytest.fixture(scope="module")
def cluster():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=":0", silence_logs=logging.ERROR)
    try:
        yield cluster
    finally:
        cluster.close()


@pytest.fixture
def client(cluster):
    with distributed.Client(cluster, set_as_default=False) as client:
        yield client


@pytest.fixture(scope="module")
def reference(disc_sample, engine, tmp_path_factory):
    """The test campaign run on the local pool: (config, database, wall time)."""
    from rockpipe.campaign.run import run_campaign

    folder = tmp_path_factory.mktemp("local")
    config = _write_config(folder / "c.toml", [disc_sample.folder])
    start = time.perf_counter()
    summary = run_campaign(config, folder / "out", workers=2, progress=False)
    wall = time.perf_counter() - start
    assert summary["backend"] == "local" and summary["n_run"] == N_IMPACTS and summary["n_failed"] == 0
    return config, database.load_database(folder / "out"), wall


# -- helpers run on the workers -------------------------------------------------------
def _cached_workers():
    from rockpipe.campaign import run

    return {repr(key): getattr(w, "n_impacts", None) for key, w in run._WORKERS.items()}


class _Exploding:
    persistent = True

    def run(self, settings):
        raise RuntimeError("exploded on purpose")


class _Killer:
    persistent = True

    def run(self, settings):
        os._exit(13)  # the worker process dies mid-chunk


def _inject(folder, kind):
    from rockpipe.campaign import run

    run._WORKERS[(folder, "auto")] = _Killer() if kind == "kill" else _Exploding()


def _forget(folder):
    from rockpipe.campaign import run

    run._WORKERS.pop((folder, "auto"), None)


def _copy(disc_sample, folder):
    shutil.copytree(disc_sample.folder, folder)
    return str(folder.resolve())


# -- tests ----------------------------------------------------------------------------
def test_dask_database_equals_local_pool_and_resumes(disc_sample, reference, client, tmp_path):
    from rockpipe.campaign.run import run_campaign

    config, expected, local_wall = reference
    start = time.perf_counter()
    summary = run_campaign(config, tmp_path / "dask", scheduler=client, progress=False)
    dask_wall = time.perf_counter() - start
    print(f"\n{N_IMPACTS} impacts: local pool (2 processes) {local_wall:.1f} s, "
          f"Dask LocalCluster (2 workers) {dask_wall:.1f} s")
    assert summary["backend"] == "dask" and summary["n_failed"] == 0 and summary["failed_chunks"] == []
    assert summary["n_run"] == N_IMPACTS and summary["n_skipped"] == 0
    got = database.load_database(tmp_path / "dask")
    pd.testing.assert_frame_equal(got, expected, check_exact=True)  # bit for bit
    assert database.read_metadata(tmp_path / "dask")["engine_version"].startswith("LAMMPS")

    # each worker process kept one persistent ImpactWorker across its chunks
    cached = client.run(_cached_workers)
    assert len(cached) == 2 and all(len(c) == 1 for c in cached.values())
    counts = [n for c in cached.values() for n in c.values()]
    assert sum(counts) >= N_IMPACTS and max(counts) > 3  # more than one chunk of 3 per instance

    again = run_campaign(config, tmp_path / "dask", scheduler=client, progress=False)
    assert again["n_run"] == 0 and again["n_skipped"] == N_IMPACTS and again["n_failed"] == 0
    pd.testing.assert_frame_equal(database.load_database(tmp_path / "dask"), expected)


def test_cli_scheduler_address(reference, cluster, tmp_path, capsys):
    from rockpipe.cli import main

    config, expected, _ = reference
    out = tmp_path / "cli"
    # a part written by an earlier, interrupted run: only the rest is run
    database.write_part(out, expected.iloc[:5], "earlier")
    args = ["dem", "campaign", str(config), "--out", str(out), "--scheduler", cluster.scheduler_address,
            "--quiet"]
    assert main(args) == 0
    assert f"{N_IMPACTS} impacts in the database ({N_IMPACTS - 5} run now, 5 already done)" \
        in capsys.readouterr().out
    pd.testing.assert_frame_equal(database.load_database(out), expected, check_exact=True)
    assert main(args) == 0
    assert f"(0 run now, {N_IMPACTS} already done)" in capsys.readouterr().out


def test_failed_chunks_are_reported_and_rerun(disc_sample, reference, client, tmp_path):
    from rockpipe.campaign.run import run_campaign

    broken = _copy(disc_sample, tmp_path / "broken")
    config = _write_config(tmp_path / "c.toml", [disc_sample.folder, broken], chunk=4, points=1)
    client.run(_inject, broken, "raise")  # every chunk of the copy fails on the workers
    try:
        summary = run_campaign(config, tmp_path / "out", scheduler=client, progress=False)
    finally:
        client.run(_forget, broken)
    n_per_sample = 2 * 3 * 2
    assert summary["n_failed"] == n_per_sample and summary["n_run"] == n_per_sample
    assert {f["config_id"] for f in summary["failed_chunks"]} == {"broken/Rb1"}
    assert len(summary["failed_chunks"]) == 3
    assert all("exploded on purpose" in f["error"] for f in summary["failed_chunks"])
    assert summary["n_rows"] == n_per_sample  # the other sample's chunks went on

    resumed = run_campaign(config, tmp_path / "out", scheduler=client, progress=False)
    assert resumed["n_skipped"] == n_per_sample and resumed["n_run"] == n_per_sample
    assert resumed["n_failed"] == 0 and resumed["n_rows"] == 2 * n_per_sample
    table = database.load_database(tmp_path / "out")
    mine = table[table["sample_id"] == disc_sample.folder.name].drop(columns=["config_id", "sample_id"])
    copy = table[table["sample_id"] == "broken"].drop(columns=["config_id", "sample_id"])
    pd.testing.assert_frame_equal(mine.reset_index(drop=True), copy.reset_index(drop=True))


def test_a_dead_worker_fails_its_chunk_only(disc_sample, reference, cluster, client, tmp_path):
    from rockpipe.campaign.run import run_campaign

    doomed = _copy(disc_sample, tmp_path / "doomed")
    config = _write_config(tmp_path / "c.toml", [doomed], chunk=12, points=1)  # one chunk
    allowed = cluster.scheduler.allowed_failures
    cluster.scheduler.allowed_failures = 0  # KilledWorker at the first death
    client.run(_inject, doomed, "kill")
    try:
        summary = run_campaign(config, tmp_path / "out", scheduler=client, progress=False)
    finally:
        cluster.scheduler.allowed_failures = allowed
        client.run(_forget, doomed)
    assert summary["n_run"] == 0 and summary["n_failed"] == 12 and summary["n_rows"] == 0
    assert "KilledWorker" in summary["failed_chunks"][0]["error"]
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the dead one
    resumed = run_campaign(config, tmp_path / "out", scheduler=client, progress=False)
    assert resumed["n_run"] == 12 and resumed["n_failed"] == 0 and resumed["counts"] == {"ok": 12}


def test_bad_scheduler_is_an_input_error(disc_sample, tmp_path):
    from rockpipe.campaign.run import run_campaign

    config = _write_config(tmp_path / "c.toml", [disc_sample.folder])
    with pytest.raises(InputError) as info:
        run_campaign(config, tmp_path / "out", scheduler=8786)
    assert info.value.parameter == "scheduler"
