"""Sensitivity of the Chant Sura impact-level diagnosis to the assumed grain size (docs/validation.md).

The recordings describe no soil, so ``rockpipe validate chant_sura --diagnose`` assumes R_b/R_m = 2. This
reruns the same diagnosis (same seed, same assumed soil otherwise) at other ratios, each on its own DEM bed
(about 1-2 min per new bed on 2 cores, cached in $ROCKPIPE_CACHE or ~/.cache/rockpipe afterwards):

    .venv/bin/python examples/validation/chant_sura_grain_size_sensitivity.py [--data-dir DIR] 1 3

Ratios above about 3.1 are refused: the largest event's boulder (0.41 m) would exceed 5 R_m, the DEM's range.
Prints one JSON line per ratio (verdict, deviance, located mismatches, pooled recorded vs baseline means);
the reports go to build/validation-sensitivity/rb<ratio>/.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from rockpipe.validation import loaders
from rockpipe.validation.chant_sura import diagnose_events, incoming_spin
from rockpipe.validation.common import default_data_dir


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ratios", type=float, nargs="+", help="R_b/R_m values to assume")
    ap.add_argument("--data-dir", default=None, help="folder holding chant_sura_2020/ (default ../shared/data)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="build/validation-sensitivity")
    a = ap.parse_args()
    root = Path(a.data_dir or default_data_dir()) / "chant_sura_2020"
    ev = loaders.read_contact_events(root / "observed_contact_events_extended.csv")
    traj = loaders.read_trajectories(root / "observed_trajectories_contact_extended.csv")
    dem = loaders.read_crop(root / "terrain_rf16_contact_extended.asc")
    normals = np.array([loaders.plane_normal(dem, x, y, r)[0] for x, y, r in ev[["x_m", "y_m", "radius_m"]].to_numpy()])
    vin = ev[["incoming_vx_mps", "incoming_vy_mps", "incoming_vz_mps"]].to_numpy()
    into = np.einsum("ij,ij->i", vin, normals) < 0       # as validate_chant_sura: events into the local plane
    spins = incoming_spin(ev, traj)
    for ratio in a.ratios:
        t = time.perf_counter()
        d = diagnose_events(Path(a.out) / f"rb{ratio:g}", ev[into].reset_index(drop=True), normals[into],
                            spins[into], ratio, list(ev["event_id"][~into]), seed=a.seed)
        print(json.dumps({"rb_rm": ratio, "seconds": round(time.perf_counter() - t, 1), "verdict": d["verdict"],
                          "deviance": d["chi2_before"], "mismatch": d["mismatch"], "named": d["mechanism"],
                          "pooled": [{k: p[k] for k in ("quantity", "mean_recorded", "mean_simulated", "welch_z")}
                                     for p in d["baseline_vs_recorded"]]}), flush=True)


if __name__ == "__main__":
    main()
