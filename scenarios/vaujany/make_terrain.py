"""Generate ``terrain.asc``: a synthetic slope like the Vaujany site (paper section 4.1).

Not the real DEM: 570 m along the slope at a uniform 38 deg (449 m horizontally, 351 m drop) from the
release point, 100 m wide, then a 20 m rounded toe and a flat 80 m run-out (the lower forest road is at
the end of the 570 m). 5 m cells, +-0.3 m uniform roughness (seed 2006). x runs downslope, y across.

Run: python make_terrain.py   (rewrites terrain.asc beside this file)
"""

from pathlib import Path

import numpy as np

CELL = 5.0
ANGLE = 38.0
X_START = 10.0                      # release point, 10 m below the upper edge (horizontal)
ALONG = 570.0                       # along-slope distance start -> road [m]
WIDTH = 100.0
TOE, RUNOUT = 20.0, 80.0            # rounded toe and flat run-out lengths (horizontal) [m]
ROUGH, SEED = 0.3, 2006


def elevation(x):
    t = np.tan(np.radians(ANGLE))
    x_toe = X_START + ALONG * np.cos(np.radians(ANGLE))
    s = np.clip((x - x_toe) / TOE, 0.0, 1.0)
    # gradient t down to the toe, then linearly to 0 over TOE metres; z = 0 on the run-out
    drop_toe = t * TOE / 2
    z = np.where(x < x_toe, (x_toe - x) * t + drop_toe, drop_toe - t * TOE * (s - s * s / 2))
    return z


def main(out=Path(__file__).with_name("terrain.asc")):
    x_end = X_START + ALONG * np.cos(np.radians(ANGLE)) + TOE + RUNOUT
    ncols, nrows = int(np.ceil(x_end / CELL)), int(round(WIDTH / CELL))
    xc = (np.arange(ncols) + 0.5) * CELL
    Z = np.tile(elevation(xc), (nrows, 1))
    Z += np.random.default_rng(SEED).uniform(-ROUGH, ROUGH, Z.shape)
    Z += 1200.0                                          # the site ranges from 1200 m to 1400+ m a.s.l.
    with open(out, "w") as f:
        f.write(f"ncols {ncols}\nnrows {nrows}\nxllcorner 0\nyllcorner 0\ncellsize {CELL:g}\nNODATA_value -9999\n")
        for row in Z[::-1]:                              # ESRI ASCII: north row first
            f.write(" ".join(f"{v:.2f}" for v in row) + "\n")
    return out


if __name__ == "__main__":
    print(main())
