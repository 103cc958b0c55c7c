"""
The stochastic bouncing model: distributions of the a_i (Figures 7-9)
=====================================================================

The bouncing model (paper section 3) relates the reflected generalized
velocity V_re = (v_x, v_y, R_b omega) to the incident one by
V_re = A V_in + R: the 3 x 3 matrix A of the impact point has coefficients
a_i drawn from a normal distribution N(M_a, Sigma_a) over the impact points
(the soil's local geometry), and R is a centred residual of covariance
Sigma (the rest of the variability).

This example runs two small impact campaigns with LAMMPS
(:func:`rockpipe.campaign.run.run_campaign`) on the beds of the soil-sample
example -- the disc bed at several boulder sizes R_b/R_m, the clump bed at
R_b = R_m -- fits the hierarchical model to every configuration with Stan
(:func:`rockpipe.bouncing.library.fit_library`, the hierarchical model with
sufficient statistics), and draws Figures 7-9 from the posterior library
(:mod:`rockpipe.bouncing.plots`). The campaigns are far smaller than the
paper's (15,000 impacts per configuration), so the posterior intervals are
wide; the code paths are the paper-sized ones.
"""

import contextlib
import io
import os
from pathlib import Path

from rockpipe.bouncing.library import fit_library
from rockpipe.bouncing.plots import figure7, figure8, figure9
from rockpipe.campaign.config import CampaignConfig
from rockpipe.campaign.run import run_campaign

QUICK = os.environ.get("ROCKPIPE_DOCS_QUICK", "0") not in ("", "0")
WORK = Path(os.environ.get("ROCKPIPE_DOCS_WORK", "rockpipe-gallery")).resolve()
FIGURES = WORK / "bouncing" / "figures"

# %%
# The beds of the soil-sample example (:ref:`sphx_glr_auto_examples_plot_01_soil_sample.py`),
# which runs first.
disc_bed, clump_bed = WORK / "samples" / "disc", WORK / "samples" / "clump"
for bed in (disc_bed, clump_bed):
    if not (bed / "sample.json").is_file():
        raise SystemExit(f"{bed} is missing: run plot_01_soil_sample.py first (same ROCKPIPE_DOCS_WORK)")

# %%
# The campaigns: every impact point x V x alpha x omega of a slice of the
# paper's Table 2 grid. A failed impact would be a row with its status; the
# fit uses the ``ok`` ones.
grid = {"speed": [5.0, 15.0], "angle_deg": [0.0, 30.0, 60.0], "spin": [-6.0, 6.0]} if QUICK else \
    {"speed": [5.0, 15.0, 25.0], "angle_deg": [0.0, 30.0, 60.0], "spin": [-6.0, 0.0, 6.0]}
campaigns = {
    "disc": ({"radius_ratios": [1.0, 2.0, 3.0] if QUICK else [0.5, 1.0, 2.0, 3.0, 5.0], **grid}, disc_bed),
    "clump": ({"radius_ratios": [1.0], **grid}, clump_bed),
}
for name, (grid_spec, bed) in campaigns.items():
    config = CampaignConfig.from_dict({"samples": {"folders": [str(bed)]}, "grid": grid_spec})
    summary = run_campaign(config, WORK / "bouncing" / f"campaign_{name}", progress=False)
    print(f"{name}: {summary['n_impacts']} impacts, by status {summary['counts']}")
    print(summary["per_config"][["n", "n_ok", "vx_re_mean", "vy_re_mean", "Rw_re_mean"]].round(3).to_string())

# %%
# One posterior fit per configuration into one library (NUTS, fixed seed;
# the diagnostics are recorded in the library's index).
library_dir = WORK / "bouncing" / "library"
chains, warmup, draws = (2, 300, 300) if QUICK else (4, 500, 500)
# PyStan reports compilation and sampling progress on the console: keep it off the page
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    for name in campaigns:
        library = fit_library(WORK / "bouncing" / f"campaign_{name}", library_dir, model="hierarchical",
                              chains=chains, warmup=warmup, draws=draws, seed=1)
print(library.table()[["grain_shape", "rb_rm", "n_points", "n_impacts", "diagnostics_ok"]].to_string())

# %%
# Figure 7: the distribution of each a_i for a new impact point, discs
# against clumps at R_b = R_m (the posterior predictive density: the
# mixture over posterior draws of N(m_i, s_i)).
disc_id = next(c for c in library.config_ids if c.startswith("disc/") and library.index[c]["rb_rm"] == 1.0)
clump_id = next(c for c in library.config_ids if c.startswith("clump/"))
figure7(library, [disc_id, clump_id], FIGURES / "figure7.png", labels=["discs", "clumps"])

# %%
# Figures 8 and 9: the means m_i and standard deviations s_i of the a_i
# against R_b/R_m (posterior median and 90 % interval).
figure8(library, FIGURES / "figure8.png")
figure9(library, FIGURES / "figure9.png")

# %%
# The shipped library
# -------------------
# rockpipe ships a posterior library fitted to larger campaigns on dense
# beds of discs and clumps (:mod:`rockpipe.data`); the same functions draw
# its Figures 7-9.
from rockpipe.bouncing.library import PosteriorLibrary
from rockpipe.bouncing.plots import library_plots
from rockpipe.data import shipped_library_path

try:
    shipped = PosteriorLibrary.load(shipped_library_path())
except FileNotFoundError as exc:
    print(f"no shipped library in this installation: {exc}")
else:
    print(shipped.table()[["grain_shape", "rb_rm", "porosity", "n_points", "n_impacts",
                           "diagnostics_ok"]].to_string())
    library_plots(shipped, WORK / "bouncing" / "shipped_figures")
