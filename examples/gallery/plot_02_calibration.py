"""
Porosity calibration against impact recordings (Figure 6)
=========================================================

The 2D porosity of the numerical soil is the DEM model's only calibration
parameter (paper sections 2.2-2.3). :func:`rockpipe.calibration.calibrate`
generates beds for every candidate generation friction (the porosity
control), runs the recorded incident conditions on them, and compares the
cumulative distributions of the reflected tangential and normal velocities
V_x^re and V_y^re with the recordings', inside a Dvoretzky-Kiefer-Wolfowitz
band around the recordings' ECDF. The chosen porosity is the one whose worse
component is closest (smallest max(KS_x, KS_y)).

No half-scale recordings ship with rockpipe, so this example makes its own
"recordings" the way the tests do: impacts on hidden DEM beds of a
generation friction (0 deg, dense) and seeds that the calibration is not
told. R_b = 2 R_m and V_in = 6 m/s (the experiments' speed).
"""

import json
import os
from pathlib import Path

from rockpipe import calibration as cal
from rockpipe.campaign.config import CampaignConfig
from rockpipe.campaign.database import load_database
from rockpipe.campaign.run import SAMPLES_DIR, run_campaign
from rockpipe.dem.settings import SampleSettings

QUICK = os.environ.get("ROCKPIPE_DOCS_QUICK", "0") not in ("", "0")
WORK = Path(os.environ.get("ROCKPIPE_DOCS_WORK", "rockpipe-gallery")).resolve() / "calibration"

# %%
# The set-up the calibration is told: the grading, R_b, the candidates and
# the seeds of its own beds (40 R_m wide beds, 30 impact points; in the
# quick build 30 R_m, 12 points, one bed per candidate).
HIDDEN_FRICTION, HIDDEN_SEEDS = 0.0, [3] if QUICK else [3, 11]
ANGLES = [0.0, 60.0]
setup = cal.setup_from_dict({
    "boulder": {"radius": 0.6},
    "soil": {"mean_radius": 0.3, "mass_ratio": 10.0, "grain_shape": "disc",
             "width_ratio": 30.0 if QUICK else 40.0},
    "candidates": {"generation_friction_deg": [0.0, 60.0]},
    "simulation": {"seeds": [1] if QUICK else [1, 2], "impact_points": 12 if QUICK else 30},
})
print(json.dumps({k: setup.to_dict()[k] for k in ("radius_ratio", "width", "frictions_deg", "seeds",
                                                   "impact_points", "confidence")}))

# %%
# The hidden beds and their impacts: the recordings (speed, angle and the
# reflected velocities only).
hidden = WORK / "hidden"
cal.generate_samples([(SampleSettings(**setup.sample_settings(HIDDEN_FRICTION), seed=s),
                       hidden / SAMPLES_DIR / f"seed{s}", setup.impact_points) for s in HIDDEN_SEEDS])
config = CampaignConfig.from_dict({
    "samples": {"seeds": HIDDEN_SEEDS, "impact_points": setup.impact_points,
                "settings": setup.sample_settings(HIDDEN_FRICTION)},
    "grid": {"radius_ratios": [setup.radius_ratio], "speed": [6.0], "angle_deg": ANGLES, "spin": [0.0]},
})
run_campaign(config, hidden, progress=False)
recordings = cal.recordings_from_database(load_database(hidden))
recordings_csv = WORK / "recordings.csv"
recordings.drop(columns="spin").to_csv(recordings_csv, index=False)
meta = json.loads((hidden / "campaign.json").read_text())["samples"]
hidden_porosity = sum(m["porosity"] for m in meta.values()) / len(meta)
print(f"{len(recordings)} recordings from hidden beds of porosity {hidden_porosity:.4f}")

# %%
# The calibration itself: the candidates' beds and impacts, the scores, the
# choice, ``report.json`` and Figure 6 (``figure6.png``).
result = cal.calibrate(recordings_csv, setup, WORK / "run")
print(f"DKW band +/- {result.band_halfwidth:.3f} ({result.confidence:.0%})")
for c in result.candidates:
    print(f"  friction {c.friction_deg:4g} deg  porosity {c.porosity:.4f}  KS_x {c.ks_x:.3f}  KS_y {c.ks_y:.3f}"
          f"  p_y {c.p_y:.3f}  {'inside' if c.within_band else 'outside'} the band")
print(f"chosen: friction {result.chosen_friction_deg:g} deg, porosity {result.chosen_porosity:.4f} "
      f"(hidden {hidden_porosity:.4f}); consistent by the two-sample KS test: {result.consistent}")
