"""A small synthetic slope scenario for the tests, the examples and the blind benchmark.

:func:`write_synthetic_scenario` writes ``terrain.asc`` (a slope steepening
down to 38 deg at the top, then 25, 10 and 3 deg), ``zones.asc`` (three
bands along the slope: 1 upper slope, 2 middle slope, 3 run-out), and a
``scenario.toml`` using the placeholder matrix law of
:func:`rockpipe.trajectory.default_test_law` with three evaluation lines.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rockpipe.errors import InputError

#: Slope breaks along x [m] and slope angles [deg] of the synthetic profile.
PROFILE = ((0.0, 38.0), (70.0, 25.0), (140.0, 10.0), (200.0, 3.0))
#: Zone bands along x [m]: (x_start, zone id).
ZONE_BANDS = ((0.0, 1), (70.0, 2), (140.0, 3))


def profile_height(x: np.ndarray) -> np.ndarray:
    """Height [m] of the piecewise-linear profile at distances ``x`` [m] (x downslope)."""
    x = np.asarray(x, float)
    z = np.zeros_like(x)
    starts = [p[0] for p in PROFILE] + [np.inf]
    for (x0, a), x1 in zip(PROFILE, starts[1:]):
        seg = np.clip(x, x0, x1) - x0
        z -= np.tan(np.radians(a)) * seg
    return z


def write_synthetic_scenario(folder, *, length: float = 260.0, width: float = 80.0, cell: float = 2.0,
                             n_boulders: int = 2000, seed: int = 1, roughness: float = 0.1,
                             n_releases: int = 1, release_spacing: float = 20.0) -> Path:
    """Write the synthetic scenario into ``folder``; returns the path of ``scenario.toml``.

    Parameters
    ----------
    length, width : float
        Extent along (x, downslope) and across (y) the slope [m].
    cell : float
        DEM cell size [m].
    n_boulders, seed : int
        ``[simulation]`` values.
    roughness : float
        Standard deviation of a fixed small white-noise roughness of the DEM [m] (seed 0).
    n_releases : int
        Release points, 4 m down from the top, across the slope ``release_spacing`` [m] apart and
        centred on its middle (1 to 5, inside the slope).
    """
    from rockpipe.checks import check_range
    n_releases = int(check_range("n_releases", n_releases, 1, 5, integer=True))
    half = 0.5 * release_spacing * (n_releases - 1)
    if not 0.0 <= half < width / 2:
        raise InputError("release_spacing", release_spacing,
                         f"0 to {width / max(n_releases - 1, 1):g} m for {n_releases} release points on a {width:g} m wide slope")
    from rockpipe.trajectory.grid import GridSpec, Raster, write_esri_ascii
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    nx, ny = int(round(length / cell)), int(round(width / cell))
    spec = GridSpec(0.0, 0.0, cell, cell, nx, ny)
    xc, yc = spec.centres()
    X, _ = np.meshgrid(xc, yc)
    Z = profile_height(X) + 200.0 + roughness * np.random.default_rng(0).standard_normal(X.shape)
    write_esri_ascii(folder / "terrain.asc", Raster(Z, spec))
    zid = np.zeros_like(X)
    for x0, k in ZONE_BANDS:
        zid[X >= x0] = k
    write_esri_ascii(folder / "zones.asc", Raster(zid, spec), fmt="%d")
    y_mid = width / 2
    text = f"""# Synthetic slope for rockpipe diagnose (written by rockpipe.diagnose.synthetic)
[terrain]
path = "terrain.asc"

[zones]
raster = "zones.asc"
[zones.soils.1]
R_m = 0.3
grain_shape = "disc"
[zones.soils.2]
R_m = 0.3
grain_shape = "disc"
[zones.soils.3]
R_m = 0.3
grain_shape = "disc"

[release]
points = [{", ".join(f"[4.0, {y_mid - half + k * release_spacing:g}]" for k in range(n_releases))}]
volume = {{ distribution = "normal", mean = 0.8, sd = 0.2 }}
density = 2650
fall_height = 3.0
velocity_sd = 0.5

[bounce]
law = "matrix"
[[bounce.nodes]]
grain_shape = "disc"
rb_rm = 1.0
M_a = [0.70, 0.02, -0.05, 0.02, -0.35, 0.01, 0.15, 0.02, 0.30]
Sigma_a_sd = [0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03]
[[bounce.nodes]]
grain_shape = "disc"
rb_rm = 5.0
M_a = [0.70, 0.02, -0.05, 0.02, -0.35, 0.01, 0.15, 0.02, 0.30]
Sigma_a_sd = [0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03]

[simulation]
n_boulders = {int(n_boulders)}
seed = {int(seed)}

[[lines]]
name = "L60"
points = [[60.0, 0.0], [60.0, {width:g}]]
[[lines]]
name = "L120"
points = [[120.0, 0.0], [120.0, {width:g}]]
[[lines]]
name = "L170"
points = [[170.0, 0.0], [170.0, {width:g}]]
"""
    path = folder / "scenario.toml"
    path.write_text(text)
    return path
