"""Run a campaign on a local process pool or a Dask cluster, resumable after a kill.

The impacts of each configuration (sample x R_b/R_m) are listed in a fixed
order (point, V, alpha, omega) and cut into chunks of ``chunk_size``. Each
chunk runs in a worker process of a :class:`~concurrent.futures.ProcessPoolExecutor`
(one per core by default); a worker process keeps one
:class:`~rockpipe.campaign.worker.ImpactWorker` (one LAMMPS instance) per
sample for its whole life, and writes the chunk's rows as a parquet part
file atomically when the chunk is done. On a restart the impacts already in
the database are skipped, so a killed campaign loses at most the chunks
that were running.

With ``scheduler`` (a Dask scheduler address or a ``distributed.Client``)
the same chunks, with the same chunk function :func:`run_chunk`, run on the
Dask cluster instead (:mod:`rockpipe.campaign.dask_backend`): each Dask
worker process keeps its LAMMPS instances across chunks the same way, but
returns the rows and the client writes the part files, as chunks complete.
The database is the same either way.

A chunk that fails as a whole (its worker process died, Dask's
``KilledWorker``, an error outside the per-impact handling) is logged and
counted in the summary (``n_failed``, ``failed_chunks``); the other chunks
go on, and running the campaign again runs the failed chunks.
"""

from __future__ import annotations

import hashlib
import logging
import math
import multiprocessing
import os
import sys
import threading
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..checks import check_range
from ..dem.sample import Sample, generate_sample
from ..dem.settings import ContactLaw, ImpactSettings
from ..errors import InputError, RockpipeError
from ..templates import deck_hash, template_path
from . import database
from .config import CampaignConfig, load_config

log = logging.getLogger(__name__)

SAMPLES_DIR = "samples"
REFLECTED = ("vx_re", "vy_re", "Rw_re")

# -- worker side ----------------------------------------------------------
_WORKERS: dict = {}
_LOCK = threading.Lock()  # one chunk at a time per process: a LAMMPS instance is not thread safe


class LiggghtsWorker:
    """Runs each impact as one LIGGGHTS process: it has no in-process binding."""

    persistent = False

    def __init__(self, folder: str):
        import tempfile

        self.sample = Sample.load(folder)
        self.scratch = Path(tempfile.mkdtemp(prefix="rockpipe-liggghts-"))

    def run(self, settings: ImpactSettings):
        from ..dem.liggghts_impact import run_liggghts_impact

        return run_liggghts_impact(self.sample, settings, self.scratch / "impact")


def _worker_for(folder: str, engine: str):
    """The process's impact runner for a sample folder and campaign engine."""
    from .worker import ImpactWorker

    key = (folder, engine)
    if key not in _WORKERS:
        if engine == "liggghts":
            _WORKERS[key] = LiggghtsWorker(folder)
        else:
            persistent = {"auto": None, "persistent": True, "fresh": False}[engine]
            _WORKERS[key] = ImpactWorker(folder, persistent=persistent)
    return _WORKERS[key]


def _row(task: dict, impact: tuple, result=None, status: str | None = None, reason: str = "") -> dict:
    point, speed, angle, spin = impact
    nan = math.nan
    row = {"config_id": task["config_id"], "sample_id": task["sample_id"], "point": int(point),
           "x": float(task["points_x"][point]), "V": float(speed), "alpha": float(angle), "omega": float(spin),
           "vx_in": nan, "vy_in": nan, "Rw_in": nan, "vx_re": nan, "vy_re": nan, "Rw_re": nan,
           "contact_duration": nan, "penetration": nan, "n_contact_phases": -1, "max_contacts": -1,
           "status": status or "error", "reason": reason}
    if result is not None:
        row.update(x=result.x, vx_in=result.v_in[0], vy_in=result.v_in[1], Rw_in=result.v_in[2],
                   vx_re=result.v_re[0], vy_re=result.v_re[1], Rw_re=result.v_re[2],
                   contact_duration=result.contact_duration, penetration=result.penetration,
                   n_contact_phases=result.n_contact_phases, max_contacts=result.max_contacts,
                   status=result.status, reason=_REASONS.get(result.status, ""))
    return row


_REASONS = {"stuck": "still in contact with the soil at max_time",
            "no_contact": "the boulder never touched the soil"}


def run_chunk(task: dict, write: bool = True) -> dict:
    """Run one chunk of impacts in a worker process (local pool or Dask worker).

    The process keeps one :class:`ImpactWorker` per sample folder across
    chunks. With ``write`` the chunk's rows are written as the part file
    ``task["part_name"]`` of ``task["out_dir"]``; without (Dask), they are
    returned as ``"rows"`` for the client to write.
    """
    with _LOCK:
        return _run_chunk(task, write)


def _run_chunk(task: dict, write: bool) -> dict:
    worker = _worker_for(task["sample_folder"], task["engine"])
    contact = ContactLaw.from_dict(task["contact"])
    rows = []
    for impact in task["impacts"]:
        point, speed, angle, spin = impact
        settings = ImpactSettings(radius_ratio=task["radius_ratio"], speed=speed, angle_deg=angle, spin=spin,
                                  point=int(point), contact=contact, **task["impact"])
        try:
            rows.append(_row(task, impact, worker.run(settings)))
        except RockpipeError as exc:  # EngineError, ParseError, InputError...
            reason = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            rows.append(_row(task, impact, status="error", reason=reason))
    result = {"n": len(rows), "persistent": worker.persistent, "pid": os.getpid()}
    if write:
        database.write_part(task["out_dir"], rows, task["part_name"])
    else:
        result["rows"] = rows
    return result


# -- main side --------------------------------------------------------------
def _samples(config: CampaignConfig, out_dir: Path) -> list[tuple[str, Sample]]:
    samples = []
    for spec in config.samples:
        if spec.folder is not None:
            samples.append((spec.sample_id, Sample.load(spec.folder)))
            continue
        folder = out_dir / SAMPLES_DIR / spec.sample_id
        try:
            sample = Sample.load(folder)
            if sample.settings != spec.settings:
                raise InputError(f"samples ({spec.sample_id})", str(folder),
                                 "a sample generated with the campaign's settings (delete the folder)")
        except RockpipeError as exc:
            if isinstance(exc, InputError):
                raise
            log.info("generating sample %s in %s", spec.sample_id, folder)
            sample = generate_sample(spec.settings, folder, n_points=spec.impact_points)
        samples.append((spec.sample_id, sample))
    return samples


def _point_indices(n_available: int, n_points: int | None) -> list[int]:
    if n_points is None:
        return list(range(n_available))
    check_range("campaign.n_points", n_points, 1, n_available, integer=True,
                note="at most the sample's impact points")
    return sorted({int(round(i)) for i in np.linspace(0, n_available - 1, n_points)})


def config_id(sample_id: str, radius_ratio: float) -> str:
    return f"{sample_id}/Rb{radius_ratio:g}"


def plan(config: CampaignConfig, out_dir: Path) -> tuple[list[dict], dict]:
    """Every chunk task of the campaign, and the samples' metadata."""
    tasks, sample_meta = [], {}
    contact_default = config.contact
    for sample_id, sample in _samples(config, out_dir):
        sample_meta[sample_id] = {"folder": str(sample.folder), "porosity": sample.porosity,
                                  "n_grains": sample.n_grains, "seed": sample.settings.seed,
                                  "grain_shape": sample.settings.grain_shape, "timestep": sample.timestep,
                                  "deck_sha256": sample.metadata.get("deck_sha256")}
        contact = (contact_default or sample.settings.contact).to_dict()
        points = _point_indices(len(sample.impact_points), config.n_points)
        for ratio in config.radius_ratios:
            cid = config_id(sample_id, ratio)
            impacts = [(p, v, a, w) for p in points for v in config.speeds for a in config.angles_deg
                       for w in config.spins]
            for k in range(0, len(impacts), config.chunk_size):
                tasks.append({"config_id": cid, "sample_id": sample_id, "sample_folder": str(sample.folder),
                              "points_x": [float(x) for x in sample.impact_points], "radius_ratio": ratio,
                              "impacts": impacts[k:k + config.chunk_size], "impact": dict(config.impact),
                              "contact": contact, "engine": config.engine, "out_dir": str(out_dir),
                              "chunk": k // config.chunk_size})
    return tasks, sample_meta


def _part_name(task: dict, partial: bool) -> str:
    safe = task["config_id"].replace("/", "_")
    digest = hashlib.sha256(repr(task["impacts"]).encode()).hexdigest()[:10]
    name = f"{safe}-c{task['chunk']:05d}-{digest}"
    if partial:
        name += f"-r{os.getpid()}-{os.urandom(3).hex()}"
    return name


def campaign_deck_hash() -> str:
    names = ("campaign_setup.lmp", "campaign_impact.lmp", "campaign_reset.lmp", "impact.lmp",
             "liggghts_impact.lmp")
    return deck_hash("".join(template_path(n).read_text() for n in names))


def _local_chunks(tasks: list[dict], n_workers: int):
    """Run the chunks on a local process pool; yield ``(task, result, error)`` as they finish."""
    context = multiprocessing.get_context("spawn")  # no fork of a process holding LAMMPS/MPI
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=context) as pool:
        futures = {pool.submit(run_chunk, t): t for t in tasks}
        try:
            for future in as_completed(futures):
                try:
                    result = future.result()
                except Exception as exc:  # BrokenProcessPool (a worker died), an error in the chunk
                    yield futures[future], None, exc
                else:
                    yield futures[future], result, None
        finally:
            for future in futures:
                future.cancel()


def run_campaign(config: CampaignConfig | str | Path, out_dir: str | Path, workers: int | None = None,
                 progress: bool = True, scheduler=None) -> dict:
    """Run (or resume) a campaign into ``out_dir``.

    Parameters
    ----------
    config : CampaignConfig or path to a TOML file
    out_dir : path
        Campaign folder (created): ``campaign.json``, ``parts/``, ``samples/``.
    workers : int, optional
        Worker processes of the local pool; default the config's ``workers``,
        else one per core. Ignored with ``scheduler``.
    progress : bool
        Show a tqdm bar (only when stderr is a terminal).
    scheduler : str or distributed.Client, optional
        Run the chunks on this Dask cluster (e.g. ``"tcp://host:8786"``)
        instead of a local process pool. The workers need rockpipe (same
        version) with LAMMPS, and the sample folders at the same paths.

    Returns
    -------
    dict
        ``n_impacts`` (planned), ``n_run`` (run and written by this call),
        ``n_skipped`` (already in the database), ``n_failed`` (impacts of the
        chunks that failed as a whole, not in the database: run again to
        retry them), ``failed_chunks`` (config_id, chunk, n and error of each),
        ``backend`` ("local" or "dask"), ``counts`` (rows by status) and
        ``per_config`` (a DataFrame indexed by config_id: n_ok, mean and
        std of vx_re, vy_re and Rw_re over the ``ok`` impacts, in m/s).
    """
    config = config if isinstance(config, CampaignConfig) else load_config(config)
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    client, own_client = None, False
    if scheduler is not None:
        from . import dask_backend

        client, own_client = dask_backend.connect(scheduler)  # fail early on a bad address
    try:
        tasks, sample_meta = plan(config, out_dir)
        return _run(config, out_dir, tasks, sample_meta, workers, progress, client)
    finally:
        if own_client:
            client.close()


def _run(config, out_dir, tasks, sample_meta, workers, progress, client) -> dict:
    from ..engine import find_engine

    deck = campaign_deck_hash()
    n_threads = None
    if client is not None:  # the engine of the workers (the client needs no LAMMPS)
        from . import dask_backend

        n_threads, engine_meta = dask_backend.check_workers(
            client, [m["folder"] for m in sample_meta.values()], __version__, deck)
    if config.engine == "liggghts":
        # LIGGGHTS runs as a program on this machine (or, on Dask, on the
        # workers, which must have it at the same place): found here first,
        # so that a missing install fails with its hint before any impact.
        from ..engine.liggghts import find_liggghts

        engine_meta = find_liggghts().describe()
    elif client is None or not engine_meta:  # no Dask worker answered yet
        engine_meta = find_engine("python").describe()
    database.write_metadata(out_dir, {
        **engine_meta, "campaign_engine": config.engine, "rockpipe_version": __version__,
        "deck_sha256": deck, "seeds": [m["seed"] for m in sample_meta.values()],
        "samples": sample_meta, "config": config.to_dict(),
    })

    done = database.done_keys(out_dir)
    todo = []
    n_skipped = 0
    for task in tasks:
        missing = [i for i in task["impacts"]
                   if (task["config_id"], int(i[0]), float(i[1]), float(i[2]), float(i[3])) not in done]
        n_skipped += len(task["impacts"]) - len(missing)
        if missing:
            partial = len(missing) != len(task["impacts"])
            task = {**task, "impacts": missing}
            task["part_name"] = _part_name(task, partial)
            todo.append(task)

    n_todo = sum(len(t["impacts"]) for t in todo)
    if client is None:
        n_workers = workers or config.workers or os.cpu_count() or 1
        n_workers = max(1, min(n_workers, len(todo))) if todo else 1
        log.info("campaign %s: %d impacts to run, %d already done, %d workers", out_dir, n_todo, n_skipped,
                 n_workers)
    else:
        log.info("campaign %s: %d impacts to run, %d already done, on the Dask cluster %s (%d threads)",
                 out_dir, n_todo, n_skipped, client.scheduler.address, n_threads)
    failed = []
    if todo:
        from tqdm import tqdm

        show = progress and sys.stderr.isatty()
        bar = tqdm(total=n_todo, unit="impact", disable=not show, smoothing=0.05)
        if client is None:
            results = _local_chunks(todo, n_workers)
        else:
            from . import dask_backend

            results = dask_backend.iter_chunks(client, run_chunk, todo)
        try:
            for task, result, error in results:
                if error is None and "rows" in result:
                    try:  # the client writes the parts of remote chunks
                        database.write_part(out_dir, result["rows"], task["part_name"])
                    except OSError as exc:
                        error = exc
                if error is not None:
                    message = f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
                    log.error("chunk %d of %s (%d impacts) failed: %s", task["chunk"], task["config_id"],
                              len(task["impacts"]), message)
                    failed.append({"config_id": task["config_id"], "chunk": task["chunk"],
                                   "n": len(task["impacts"]), "error": message})
                bar.update(len(task["impacts"]))
        finally:
            results.close()
            bar.close()
    n_failed = sum(f["n"] for f in failed)
    if failed:
        log.error("%d chunk(s) failed (%d impacts, not in the database); run the campaign again to retry them",
                  len(failed), n_failed)
    return summarize(out_dir, {t["config_id"] for t in tasks}, n_impacts=sum(len(t["impacts"]) for t in tasks),
                     n_run=n_todo - n_failed, n_skipped=n_skipped, n_failed=n_failed,
                     failed_chunks=sorted(failed, key=lambda f: (f["config_id"], f["chunk"])),
                     backend="local" if client is None else "dask")


def summarize(out_dir: str | Path, config_ids: set[str] | None = None, **extra) -> dict:
    """Counts by status and statistics of the reflected velocities per configuration."""
    table = database.load_database(out_dir)
    if config_ids is not None:
        table = table[table["config_id"].isin(sorted(config_ids))]
    counts = {str(k): int(v) for k, v in table["status"].value_counts().items()}
    ok = table[table["status"] == "ok"]
    per_config = ok.groupby("config_id")[list(REFLECTED)].agg(["mean", "std"])
    per_config.columns = [f"{c}_{s}" for c, s in per_config.columns]
    per_config.insert(0, "n_ok", ok.groupby("config_id").size())
    per_config.insert(0, "n", table.groupby("config_id").size())
    return {**extra, "n_rows": int(len(table)), "counts": counts, "per_config": per_config}


def report(summary: dict) -> int:
    """Print a campaign summary; the exit code (1 when chunks failed)."""
    print(f"{summary['n_rows']} impacts in the database ({summary['n_run']} run now, "
          f"{summary['n_skipped']} already done); by status: {summary['counts']}")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(summary["per_config"])
    failed = summary.get("failed_chunks") or []
    if failed:
        print(f"{len(failed)} chunk(s) failed ({summary['n_failed']} impacts, not in the database); "
              "run the same command again to retry them:", file=sys.stderr)
        for f in failed:
            print(f"  {f['config_id']} chunk {f['chunk']} ({f['n']} impacts): {f['error']}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m rockpipe.campaign CONFIG OUT_DIR [--workers N] [--scheduler ADDRESS] [--quiet]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m rockpipe.campaign", description=main.__doc__)
    parser.add_argument("config")
    parser.add_argument("out_dir")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run on this Dask scheduler (e.g. tcp://host:8786) instead of a local pool")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    try:
        summary = run_campaign(args.config, args.out_dir, workers=args.workers, progress=not args.quiet,
                               scheduler=args.scheduler)
    except RockpipeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return report(summary)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
