"""Build rockpipe's shipped posterior library: samples -> campaigns -> fits -> compact library.

The recipe behind ``rockpipe/data/library`` (see ``docs/library.md``). Every
stage is resumable: run the same command again after an interruption and
only what is missing runs (samples are reused when their settings match,
campaigns skip the impacts already in their database, ``fit_library``
skips up-to-date fits, the compact copy is always rewritten from the fits).

Stages
------
1. **samples**: one 2D bed per grain shape by gravity deposition (paper
   Table 1: mass ratio 10, R_m = 0.3 m, depth 12.5 R_m, 150 R_m wide,
   generation friction 0 deg: the dense soil of the Vaujany application,
   paper 4.2), 100 impact points each.
2. **campaigns**: one campaign folder per (shape, R_b/R_m), over the
   3 x 3 x 3 slice of the paper's Table 2 (V in {5, 15, 25} m/s, alpha in
   {0, 30, 60} deg, omega in {-6, 0, 6} rad/s) at ``--points`` points.
   One folder per configuration so that an interrupted build keeps every
   finished configuration whole.
3. **fits**: ``rockpipe.bouncing.fit_library`` with the marginal model
   (A_p integrated out), 4 chains x (500 + 1000), one library per campaign.
4. **compact**: the posterior draws of ``M_a`` and ``Sigma_a`` only,
   thinned (evenly, per chain, no random draw) to ``--keep-draws`` per node,
   merged into one library folder (``index.json`` + one ``.nc`` per node)
   with ``provenance.json`` (rockpipe commit, campaign database hashes,
   seeds, porosities, LAMMPS version, fit diagnostics).

Usage (the shipped library)::

    .venv/bin/python scripts/build_library.py --work build/library --out rockpipe/data/library

Seeds: sample ``--sample-seed`` (discs) and ``--sample-seed + 1`` (clumps);
Stan ``--fit-seed``. All are written to ``provenance.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("build_library")

ROOT = Path(__file__).resolve().parents[1]
#: The 3 x 3 x 3 slice of the paper's Table 2 used by the main job.
GRID = {"speed": [5.0, 15.0, 25.0], "angle_deg": [0.0, 30.0, 60.0], "spin": [-6.0, 0.0, 6.0]}
SAMPLE_POINTS = 100
FIT = {"model": "marginal", "chains": 4, "warmup": 500, "draws": 1000}


def sample_settings(shape: str, seed: int):
    """The paper's Table 1 bed, dense (generation friction 0 deg), 150 R_m wide."""
    from rockpipe.dem.settings import SampleSettings

    return SampleSettings(grain_shape=shape, mean_radius=0.3, mass_ratio=10.0, depth_ratio=12.5,
                          width_ratio=150.0, generation_friction_deg=0.0, aspect_ratio_range=(1.0, 4.0),
                          seed=seed)


def ensure_sample(folder: Path, shape: str, seed: int):
    """Load the bed in ``folder`` if it was made with the same settings, else generate it."""
    from rockpipe.dem.sample import Sample, generate_sample
    from rockpipe.errors import SampleError

    settings = sample_settings(shape, seed)
    try:
        sample = Sample.load(folder)
        if sample.settings == settings and len(sample.impact_points) == SAMPLE_POINTS:
            return sample
        raise SystemExit(f"{folder} holds a sample with other settings: delete it or choose another --work")
    except SampleError:
        pass
    t0 = time.perf_counter()
    log.info("generating the %s bed (seed %d) in %s", shape, seed, folder)
    sample = generate_sample(settings, folder, n_points=SAMPLE_POINTS)
    log.info("%s bed: porosity %.4f, %d grains, %.0f s", shape, sample.porosity, sample.n_grains,
             time.perf_counter() - t0)
    return sample


def run_config_campaign(sample, ratio: float, n_points: int, out: Path, workers: int) -> dict:
    """Run (or resume) the campaign of one (sample, R_b/R_m) configuration."""
    from rockpipe.campaign.config import CampaignConfig
    from rockpipe.campaign.run import run_campaign

    config = CampaignConfig.from_dict({
        "campaign": {"n_points": n_points, "workers": workers, "chunk_size": 27},
        "samples": {"folders": [str(sample.folder)]},
        "grid": {"radius_ratios": [ratio], **GRID}})
    t0 = time.perf_counter()
    summary = run_campaign(config, out, workers=workers, progress=False)
    summary["seconds"] = time.perf_counter() - t0
    log.info("campaign %s: %d run, %d skipped, %s, %.0f s (%.3f s/impact wall)", out.name, summary["n_run"],
             summary["n_skipped"], summary["counts"], summary["seconds"],
             summary["seconds"] / max(summary["n_run"], 1))
    return summary


def campaign_folder(work: Path, shape: str, ratio: float) -> Path:
    return work / "campaigns" / f"{shape}_Rb{ratio:g}"


def database_sha256(folder: Path) -> str:
    """SHA-256 over the campaign's parquet parts (names and bytes, sorted by name)."""
    h = hashlib.sha256()
    for part in sorted((folder / "parts").glob("part-*.parquet")):
        h.update(part.name.encode())
        h.update(part.read_bytes())
    return h.hexdigest()


def fit_config(campaign: Path, fits: Path, seed: int):
    from rockpipe.bouncing.library import fit_library

    return fit_library(campaign, fits, parametrization="auto", seed=seed, backend="pystan",
                       progress=lambda m: log.info("fit %s", m), **FIT)


def thin_indices(n: int, keep: int) -> np.ndarray:
    """``keep`` evenly spaced indices out of ``n`` (all when ``keep >= n``); deterministic."""
    if keep >= n:
        return np.arange(n)
    return np.unique(np.floor((np.arange(keep) + 0.5) * n / keep).astype(int))


def compact_node(idata, keep: int, attrs: dict):
    """An InferenceData with only the thinned draws of M_a and Sigma_a (named dims kept)."""
    import arviz as az

    post = idata.posterior
    n_chain = post.sizes["chain"]
    per_chain = max(1, keep // n_chain)
    idx = thin_indices(post.sizes["draw"], per_chain)
    small = post[["M_a", "Sigma_a"]].isel(draw=idx)
    # float32 halves the size; 7 significant digits are far below the posterior spread.
    small = small.assign_coords(draw=np.arange(len(idx))).astype(np.float32)
    small.attrs = {}
    S = small["Sigma_a"].values.astype(float)
    if (np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2))).min(axis=-1) <= 0).any():
        raise RuntimeError(f"{attrs.get('config_id')}: a float32 Sigma_a draw is not positive definite")
    out = az.InferenceData(posterior=small)
    out.attrs.update({k: v for k, v in attrs.items() if v is not None})
    return out


def git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def compact_library(fit_dirs: list[Path], campaigns: dict, out: Path, keep: int, provenance_extra: dict) -> dict:
    """Merge the fitted libraries into a compact library folder with provenance.json."""
    from rockpipe import __version__
    from rockpipe.bouncing.library import INDEX_FILE, INDEX_VERSION, PosteriorLibrary, config_file_name
    from rockpipe.rundir import write_json_atomic
    from rockpipe.campaign.database import read_metadata

    out.mkdir(parents=True, exist_ok=True)
    index, nodes = {}, {}
    for fit_dir in fit_dirs:
        lib = PosteriorLibrary.load(fit_dir)
        campaign = campaigns[fit_dir]
        meta = read_metadata(campaign)
        for cid, entry in lib.index.items():
            idata = lib.idata(cid)
            db_hash = database_sha256(campaign)
            name = config_file_name(cid)
            attrs = {"config_id": cid, "grain_shape": entry["grain_shape"], "rb_rm": entry["rb_rm"],
                     "porosity": entry["porosity"], "database_sha256": entry["database_sha256"],
                     "campaign_parts_sha256": db_hash, "model": entry["model"], "seed": entry["seed"],
                     "diagnostics_ok": int(entry["diagnostics_ok"]),
                     "diagnostics": idata.attrs.get("diagnostics"),
                     "source_chains": entry["chains"], "source_draws": entry["draws"],
                     "stan_version": idata.attrs.get("stan_version"),
                     "backend": idata.attrs.get("backend"), "rockpipe_version": __version__}
            small = compact_node(idata, keep, attrs)
            tmp = out / (name + ".tmp")
            small.to_netcdf(str(tmp), engine="h5netcdf", compress=True)
            tmp.replace(out / name)
            n_kept = small.posterior.sizes["chain"] * small.posterior.sizes["draw"]
            index[cid] = {**entry, "file": name, "kept_draws": int(n_kept)}
            sample = meta["samples"][entry["sample_id"]]
            nodes[cid] = {
                "grain_shape": entry["grain_shape"], "rb_rm": entry["rb_rm"], "porosity": entry["porosity"],
                "sample_id": entry["sample_id"], "sample_seed": sample["seed"], "n_grains": sample["n_grains"],
                "timestep": sample["timestep"], "campaign": campaign.name,
                "campaign_parts_sha256": db_hash, "database_sha256": entry["database_sha256"],
                "lammps_version": meta.get("engine_version"), "engine": meta.get("engine"), "deck_sha256": meta.get("deck_sha256"),
                "n_points": entry["n_points"], "n_impacts": entry["n_impacts"],
                "fit": {k: entry[k] for k in ("model", "chains", "warmup", "draws", "seed", "parametrization",
                                              "backend", "fit_seconds")},
                "kept_draws": int(n_kept),
                "diagnostics": {k: entry.get(k) for k in ("diagnostics_ok", "rhat", "ess_bulk", "ess_tail",
                                                         "divergences", "treedepth_saturation", "bfmi",
                                                         "failures")},
                "stan_version": idata.attrs.get("stan_version"),
            }
            log.info("compact %s: %d draws kept, %.0f kB", cid, n_kept, (out / name).stat().st_size / 1024)
    for stale in out.glob("*.nc"):
        if stale.name not in {e["file"] for e in index.values()}:
            stale.unlink()
    write_json_atomic(out / INDEX_FILE, {"version": INDEX_VERSION, "entries": index},
                      default=lambda v: v.item() if hasattr(v, "item") else str(v))
    provenance = {"rockpipe_version": __version__, "rockpipe_commit": git_commit(),
                  "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                  "recipe": "scripts/build_library.py", "grid": GRID, "sample_points": SAMPLE_POINTS,
                  "licence": "GPL-2.0-or-later (see rockpipe/data/README.md)", **provenance_extra, "nodes": nodes}
    (out / "provenance.json").write_text(json.dumps(provenance, indent=2, sort_keys=True, default=str) + "\n")
    return provenance


def recipe_command(args) -> str:
    """The full command (every recipe option spelled out) that rebuilds this library."""
    ratios = lambda rs: " ".join(f"{r:g}" for r in rs)
    return (f"scripts/build_library.py --points {args.points} --disc-ratios {ratios(args.disc_ratios)} "
            f"--clump-points {args.clump_points} --clump-ratios {ratios(args.clump_ratios)} "
            f"--workers {args.workers} --sample-seed {args.sample_seed} --fit-seed {args.fit_seed} "
            f"--keep-draws {args.keep_draws}").replace("  ", " ").strip()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=ROOT / "build" / "library",
                   help="folder of the samples, campaigns and full fits (resumable)")
    p.add_argument("--out", type=Path, default=ROOT / "rockpipe" / "data" / "library",
                   help="the compact library folder")
    p.add_argument("--disc-ratios", type=float, nargs="*", default=[1.0, 2.0, 3.0, 4.0, 5.0])
    p.add_argument("--clump-ratios", type=float, nargs="*", default=[],
                   help="R_b/R_m of clump beds (none in the shipped library: compute budget)")
    p.add_argument("--points", type=int, default=30, help="impact points per disc configuration")
    p.add_argument("--clump-points", type=int, default=30, help="impact points per clump configuration")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--sample-seed", type=int, default=1)
    p.add_argument("--fit-seed", type=int, default=1)
    p.add_argument("--keep-draws", type=int, default=1000, help="draws of M_a and Sigma_a kept per node")
    p.add_argument("--stages", nargs="*", default=["campaigns", "fits", "compact"],
                   choices=["campaigns", "fits", "compact"])
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", stream=sys.stdout)
    work = args.work.resolve()
    shapes = [("disc", args.disc_ratios, args.points, args.sample_seed),
              ("clump", args.clump_ratios, args.clump_points, args.sample_seed + 1)]
    configs = [(shape, r, n, seed) for shape, ratios, n, seed in shapes for r in ratios]
    campaigns, fit_dirs, timings = {}, [], {}
    for shape, ratio, n_points, seed in configs:
        folder = campaign_folder(work, shape, ratio)
        fit_dir = work / "fits" / folder.name
        if "campaigns" in args.stages:
            sample = ensure_sample(work / "samples" / f"{shape}_dense_seed{seed}", shape, seed)
            timings[folder.name] = run_config_campaign(sample, ratio, n_points, folder, args.workers)["seconds"]
        if "fits" in args.stages:
            lib = fit_config(folder, fit_dir, args.fit_seed)
            if lib.errors:
                log.error("fit %s: %s", folder.name, lib.errors)
        if (fit_dir / "index.json").is_file():
            campaigns[fit_dir] = folder
            fit_dirs.append(fit_dir)
    if "compact" in args.stages:
        extra = {"sample_seeds": {s: seed for s, _, _, seed in shapes}, "fit_seed": args.fit_seed,
                 "keep_draws": args.keep_draws, "build_command": recipe_command(args),
                 "last_invocation": " ".join(["scripts/build_library.py", *(argv or sys.argv[1:])])}
        prov = compact_library(fit_dirs, campaigns, args.out.resolve(), args.keep_draws, extra)
        size = sum(f.stat().st_size for f in args.out.resolve().iterdir() if f.is_file())
        log.info("compact library %s: %d nodes, %.0f kB", args.out, len(prov["nodes"]), size / 1024)
    if timings:
        log.info("campaign wall times [s]: %s", {k: round(v) for k, v in timings.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
