"""Run a campaign's chunks on a Dask cluster (``run_campaign(..., scheduler=...)``).

The chunk function is the same as the local pool's,
:func:`rockpipe.campaign.run.run_chunk`, called with ``write=False``: it
runs in a Dask worker process, keeps that process's persistent LAMMPS
instance per sample (the module-level cache of :mod:`rockpipe.campaign.run`
lives as long as the worker process), and returns the chunk's rows. The
client writes the parquet parts as chunks complete, so the workers need no
access to the campaign folder, and an interrupted run resumes like a local
one.

Workers need rockpipe (same version, same deck templates) with the LAMMPS
Python binding, and the sample folders at the same absolute path as on the
client (a shared filesystem, or a copy); :func:`check_workers` verifies
this on the connected workers before anything is submitted.
"""

from __future__ import annotations

import logging
import os
import uuid
from typing import Iterator

from ..errors import InputError

log = logging.getLogger(__name__)


def connect(scheduler):
    """A ``distributed.Client`` for ``scheduler`` (an address or a Client) and whether we own it."""
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - dask[distributed] is a dependency
        raise InputError("scheduler", scheduler, "dask[distributed] installed on the client") from exc
    if isinstance(scheduler, Client):
        return scheduler, False
    if not isinstance(scheduler, str) or not scheduler:
        raise InputError("scheduler", scheduler, "a scheduler address such as 'tcp://host:8786' or a "
                         "distributed.Client")
    try:
        return Client(scheduler, timeout="20s", set_as_default=False), True
    except (OSError, TimeoutError) as exc:
        raise InputError("scheduler", scheduler, f"a reachable Dask scheduler ({exc})") from None


def _probe(folders: list[str]) -> dict:
    """On a worker: what it has of what a campaign needs."""
    from .. import __version__
    from ..engine import find_engine
    from .run import campaign_deck_hash

    probe = {"rockpipe": __version__, "deck_sha256": campaign_deck_hash(),
             "missing": [f for f in folders if not os.path.isfile(os.path.join(f, "sample.json"))]}
    try:
        probe["engine"] = find_engine("python").describe()
    except Exception as exc:  # EngineNotFoundError: no LAMMPS binding on the worker
        probe["engine"] = None
        probe["engine_error"] = f"{type(exc).__name__}: {exc}"
    return probe


def check_workers(client, folders: list[str], version: str, deck_sha256: str) -> tuple[int, dict | None]:
    """Check the connected workers (InputError if one cannot run the campaign).

    Returns the number of worker threads and the workers' engine description
    (``None`` when no worker is connected yet).
    """
    address = client.scheduler.address
    try:
        probes = client.run(_probe, sorted(set(folders)))
    except Exception as exc:  # rockpipe not importable on a worker, ...
        raise InputError("scheduler", address, f"workers that can import rockpipe ({type(exc).__name__}: "
                         f"{exc})") from None
    if not probes:
        log.warning("no Dask worker connected to %s yet: chunks wait until one joins", address)
    for worker, probe in sorted(probes.items()):
        if probe["rockpipe"] != version or probe["deck_sha256"] != deck_sha256:
            raise InputError("scheduler", address,
                             f"workers running rockpipe {version} with the client's deck templates "
                             f"(worker {worker} has rockpipe {probe['rockpipe']}, decks "
                             f"{probe['deck_sha256'][:12]} vs {deck_sha256[:12]})")
        if probe["missing"]:
            raise InputError("scheduler", address,
                             f"workers that see the sample folders at the client's paths (worker {worker} "
                             f"lacks {', '.join(probe['missing'])})")
        if probe["engine"] is None:
            raise InputError("scheduler", address, f"workers with the LAMMPS Python binding (worker {worker}: "
                             f"{probe['engine_error']})")
    engines = {tuple(sorted(p["engine"].items())) for p in probes.values()}
    if len(engines) > 1:
        raise InputError("scheduler", address, f"workers with the same LAMMPS (found {sorted(engines)})")
    threads = client.nthreads()
    if any(n > 1 for n in threads.values()):
        log.warning("Dask workers with several threads run their chunks one at a time (one LAMMPS "
                    "instance per process); start them with --nthreads 1 and --nworkers N instead")
    return sum(threads.values()), (dict(next(iter(engines))) if engines else None)


def iter_chunks(client, function, tasks: list[dict]) -> Iterator[tuple[dict, dict | None, BaseException | None]]:
    """Submit ``function(task, write=False)`` for every task; yield ``(task, result, error)`` as they finish."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    futures = {}
    for task in tasks:
        remote = {k: v for k, v in task.items() if k != "out_dir"}  # workers do not write
        future = client.submit(function, remote, write=False, pure=False,
                               key=f"rockpipe-chunk-{task['part_name']}-{token}")
        futures[future] = task
    try:
        for future in as_completed(futures, loop=client.loop):  # the client need not be the default
            task = futures[future]
            try:
                result = future.result()
            except Exception as exc:  # KilledWorker, an error in the chunk, a lost scheduler...
                yield task, None, exc
            else:
                yield task, result, None
            future.release()
    finally:
        pending = [f for f in futures if not f.done()]
        if pending:  # interrupted: stop the cluster's work on this campaign
            try:
                client.cancel(pending)
            except Exception:  # pragma: no cover - scheduler already gone
                pass


__all__ = ["check_workers", "connect", "iter_chunks"]
