"""
Trajectories on the Vaujany slope: EL1 and the pass-frequency map (Figures 11-12)
=================================================================================

The 3D trajectory model (paper section 4.2) throws boulders down the
shipped scenario ``scenarios/vaujany`` (a synthetic slope like the Vaujany
site, 38 deg, boulders of 0.8 +- 0.15 m^3 released after a 5 m fall; see its
README) with the stochastic bouncing model at every impact.
:func:`rockpipe.trajectory.cli.run_scenario` runs it and writes the run
folder; its figures are shown as the run writes them:

* ``lines_histograms.png`` -- the distributions of the passing height
  H^max and of the translational kinetic energy Ec^max at the evaluation
  line EL1, 185 m down the slope (Figure 11);
* ``map_frequency.png`` -- the pass frequency of every cell (Figure 12);
* ``map_energy.png`` -- the 95th percentile of the kinetic energy.

The bounce law is the one the scenario's ``[bounce]`` table names: the
posterior library shipped with rockpipe (:mod:`rockpipe.data`, dense disc
beds, R_b/R_m = 1-5), fitted to rockpipe's own DEM impacts and not tuned to
the site (see the scenario's README): the distributions are the pipeline's,
not a reproduction of the paper's field data.
"""

import os
from pathlib import Path

import pandas as pd

import rockpipe
from rockpipe.trajectory.cli import run_scenario

QUICK = os.environ.get("ROCKPIPE_DOCS_QUICK", "0") not in ("", "0")
WORK = Path(os.environ.get("ROCKPIPE_DOCS_WORK", "rockpipe-gallery")).resolve()
SCENARIO = Path(rockpipe.__file__).resolve().parents[1] / "scenarios" / "vaujany" / "scenario.toml"

# %%
# 10,000 boulders (2,000 in the quick build), the scenario's seed 2006.
result, manifest = run_scenario(SCENARIO, WORK / "vaujany", boulders=2000 if QUICK else 10_000)
print(f"{result.n_boulders} boulders, end reasons {result.reason_counts()}")

# %%
# At EL1: statistics of H^max [m] and Ec^max [kJ] of the boulders that
# crossed it (the paper's Table 2 gives 1.4 +- 1.1 m and 205 +- 169 kJ for
# the experiments).
summary = pd.read_csv(WORK / "vaujany" / "lines_summary.csv").set_index("line")
el1 = summary.loc["EL1"]
print(f"EL1 crossed by {int(el1['n_crossed'])} boulders ({el1['fraction']:.1%})")
print(f"H^max  mean {el1['H_max_mean']:.3f} m, median {el1['H_max_p50']:.3f} m, p95 {el1['H_max_p95']:.3f} m")
print(f"Ec^max mean {el1['Ec_max_mean'] / 1e3:.0f} kJ, median {el1['Ec_max_p50'] / 1e3:.0f} kJ, "
      f"p95 {el1['Ec_max_p95'] / 1e3:.0f} kJ")
