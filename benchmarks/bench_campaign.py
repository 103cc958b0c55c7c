"""Benchmark: a campaign's impacts in a persistent worker vs one ``lmp`` process each.

On the same sample and the same impacts (a seeded random subset of the
paper's grid, 60 by default), in the same run:

* "persistent": :class:`rockpipe.campaign.worker.ImpactWorker`, one LAMMPS
  instance for all impacts (bed rebuilt in memory before each impact);
* "run_impact": :func:`rockpipe.dem.impact.run_impact` in-process, a fresh
  LAMMPS instance per impact (for reference);
* "lmp process": the deck rendered on ``run_impact``'s path
  (``impact.lmp.template``) run as ``.venv/bin/lmp -in deck`` in a
  subprocess, one process per impact, plus the parse of its dump.

Prints per-impact costs, the ratio, the agreement of the reflected
velocities, the throughput of ``run_campaign`` with 2 workers on the same
subset, and the projected wall time of a 15,000-impact configuration.

    .venv/bin/python benchmarks/bench_campaign.py [--impacts 60] [--sample FOLDER] [--width-ratio 150]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rockpipe.campaign.config import DEFAULT_ANGLES, DEFAULT_SPEEDS, DEFAULT_SPINS, CampaignConfig
from rockpipe.campaign.database import load_database
from rockpipe.campaign.run import run_campaign
from rockpipe.campaign.worker import ImpactWorker
from rockpipe.dem.impact import analyse_trajectory, impact_values, run_impact
from rockpipe.dem.sample import Sample, generate_sample
from rockpipe.dem.settings import ImpactSettings, SampleSettings
from rockpipe.parsing import read_dump, read_key_values
from rockpipe.rundir import RunFolder
from rockpipe.templates import render

CAMPAIGN_SIZE = 15_000


def lmp_process(lmp: Path, sample: Sample, settings: ImpactSettings, folder: Path) -> tuple[float, tuple]:
    """Render the one-off deck, run it as its own process; (seconds, v_re)."""
    run = RunFolder.create(folder)
    values, _ = impact_values(sample, settings, run)
    run.write_deck(render("impact.lmp", values))
    start = time.perf_counter()
    subprocess.run([str(lmp), "-in", str(run.deck), "-log", str(run.log), "-screen", "none", "-nocite"],
                   cwd=run.path, check=True, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    keys = read_key_values(run.log)
    track = read_dump(run.file("boulder.dump"))
    result = analyse_trajectory(track, settings.radius_ratio * sample.settings.mean_radius, values["timestep"],
                                halted=float(keys.get("halted", 0)) > 0.5)
    return time.perf_counter() - start, result["v_re"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--impacts", type=int, default=60)
    parser.add_argument("--sample", type=Path, default=None, help="an existing sample folder")
    parser.add_argument("--width-ratio", type=float, default=150.0,
                        help="width / R_m of the generated sample (default 150, the campaign bed)")
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="rockpipe-bench-campaign-"))
    if args.sample is not None:
        sample = Sample.load(args.sample)
    else:
        t0 = time.perf_counter()
        sample = generate_sample(SampleSettings(width_ratio=args.width_ratio, seed=args.seed), work / "sample",
                                 n_points=100)
        print(f"generated the sample in {time.perf_counter() - t0:.1f} s")
    grid = list(itertools.product(range(len(sample.impact_points)), DEFAULT_SPEEDS, DEFAULT_ANGLES,
                                  DEFAULT_SPINS))
    subset = sorted(random.Random(args.seed).sample(grid, args.impacts))
    cases = [ImpactSettings(speed=v, angle_deg=a, spin=w, point=p) for p, v, a, w in subset]
    lmp = Path(sys.prefix) / "bin" / "lmp"

    persistent, fresh, process = [], [], []
    same, worst = 0, 0.0
    with ImpactWorker(sample) as worker:
        worker.run(cases[0])  # the one-off set-up, reported separately
        for k, s in enumerate(cases):  # interleaved: drift hits every side alike
            t = time.perf_counter()
            r_p = worker.run(s)
            persistent.append(time.perf_counter() - t)
            t = time.perf_counter()
            r_f = run_impact(sample, s, work / "fresh" / f"{k:03d}", engine="python")
            fresh.append(time.perf_counter() - t)
            dt, v_lmp = lmp_process(lmp, sample, s, work / "lmp" / f"{k:03d}")
            process.append(dt)
            same += r_p.v_re == r_f.v_re
            for a, b in zip(r_p.v_re, v_lmp):
                worst = max(worst, abs(a - b) / max(abs(b), 1e-12))

    config = CampaignConfig.from_dict({"campaign": {"chunk_size": 10},
                                       "samples": {"folders": [str(sample.folder)]},
                                       "grid": {"speed": [10.0, 20.0], "angle_deg": [0.0, 30.0, 60.0],
                                                "spin": [0.0]},
                                       })
    config = dataclasses.replace(config, n_points=max(1, args.impacts // 6))
    t = time.perf_counter()
    summary = run_campaign(config, work / "campaign", workers=2, progress=False)
    wall = time.perf_counter() - t
    n_campaign = len(load_database(work / "campaign"))

    p, f, q = statistics.mean(persistent), statistics.mean(fresh), statistics.mean(process)
    print(f"sample: {sample.n_discs} discs, {sample.settings.width:g} m wide; {len(cases)} impacts")
    print(f"persistent worker   : {p * 1e3:8.2f} ms per impact (median {statistics.median(persistent) * 1e3:.2f})")
    print(f"run_impact in-proc. : {f * 1e3:8.2f} ms per impact (median {statistics.median(fresh) * 1e3:.2f})")
    print(f"lmp process each    : {q * 1e3:8.2f} ms per impact (median {statistics.median(process) * 1e3:.2f})")
    print(f"ratio lmp process / persistent: {q / p:.1f}x;  run_impact / persistent: {f / p:.1f}x")
    print(f"reflected velocities: persistent == run_impact bit for bit in {same}/{len(cases)}; "
          f"max relative difference to the lmp process: {worst:.2e} (its dump has 10 digits)")
    print(f"run_campaign, 2 workers: {n_campaign} impacts in {wall:.1f} s wall "
          f"({wall / max(n_campaign, 1) * 1e3:.1f} ms per impact, process start-up included); "
          f"status {summary['counts']}")
    print(f"projected wall time of a {CAMPAIGN_SIZE}-impact configuration with 2 workers: "
          f"persistent {CAMPAIGN_SIZE * p / 2 / 60:.1f} min, lmp process per impact "
          f"{CAMPAIGN_SIZE * q / 2 / 60:.1f} min (assumes 2 cores scale linearly)")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
