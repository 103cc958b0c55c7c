"""Tests of the rolling phase, the release/hole errors, Dask runs and the engine extensions (issue 5)."""

from __future__ import annotations

import numpy as np
import pytest

from rockpipe.errors import InputError
from rockpipe.trajectory import (AirDrag, ClassicalBounceLaw, Extensions, Forest, GridSpec, Raster, Release,
                                 SoilParams, ZoneDissipation, Zones, default_test_law, roughen_terrain, simulate,
                                 surface_from_dem, surface_from_mesh)
from rockpipe.trajectory.terrain import boundary_loops

G = 9.81


def _dem(fun, n=(60, 30), h=1.0, x0=0.0):
    spec = GridSpec(x0, 0.0, h, h, n[0], n[1])
    xc, yc = spec.centres()
    X, Y = np.meshgrid(xc, yc)
    return surface_from_dem(Raster(fun(X, Y), spec)), spec


def _plane(angle, n=(200, 20)):
    t = np.tan(np.radians(angle))
    return _dem(lambda X, Y: 100.0 - t * X, n)[0]


def _first_roll(r):
    imp = r.impacts
    return imp[imp.rolled & (imp.Vre_n == 0)].groupby("boulder").head(1).set_index("boulder")


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_rolling_stops_where_the_constant_deceleration_says(engine):
    # 8 deg plane, mu_roll 0.3 > tan 8 deg: a boulder set rolling downhill decelerates at
    # 5/7 g (mu cos - sin) and stops after v^2 / (2 a); no kinks, so one facet after another
    angle, mu = 8.0, 0.3
    surf = _plane(angle)
    rel = Release(points=[[20.0, 10.0]], velocity=(6.0, 0.0, -6.0 * np.tan(np.radians(angle))), fall_height=0.0,
                  volume=("fixed", 0.5))
    r = simulate(surf, Zones.uniform(SoilParams(0.3, "disc")), rel, ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0), 3,
                 seed=1, engine=engine, mu_roll=mu, deviation=False)
    assert r.reason_counts() == {"stopped": 3}
    first = _first_roll(r)
    th = np.radians(angle)
    a = 5.0 / 7.0 * G * (mu * np.cos(th) - np.sin(th))
    for b in range(3):
        row = first.loc[b]
        assert row.Vre_t == pytest.approx(row.Vin_t / 1.4, rel=1e-9)        # no spin: 5/7 of v_t
        d = np.linalg.norm(r.stop_position[b] - row[["x", "y", "z"]].to_numpy(float))
        assert d == pytest.approx(row.Vre_t ** 2 / (2 * a), rel=1e-6)
        assert r.n_impacts[b] <= 3                                             # not dozens of hops


def test_rolling_accelerates_on_a_steep_plane_and_zone_mu_applies():
    angle = 30.0
    surf = _plane(angle, n=(120, 20))
    rel = Release(points=[[10.0, 10.0]], velocity=(2.0, 0.0, 0.0), fall_height=0.0, volume=("fixed", 0.5))
    law = ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0)
    out = {}
    for mu in (0.2, 0.4):
        zones = Zones(None, {1: SoilParams(0.3, "disc", {"mu_roll": mu})})
        r = simulate(surf, zones, rel, law, 2, seed=0, deviation=False, lines=[[[80.0, 0.0], [80.0, 20.0]]])
        first = _first_roll(r).loc[0]
        th = np.radians(angle)
        a = 5.0 / 7.0 * G * (np.sin(th) - mu * np.cos(th))
        s = (80.0 - first.x) / np.cos(th)
        v = np.sqrt(first.Vre_t ** 2 + 2 * a * s)
        assert r.line_ecmax[0, 0] == pytest.approx(0.5 * r.mass[0] * v ** 2, rel=1e-6)
        assert r.line_hmax[0, 0] == 0.0                                       # rolling: the centre is on the ground
        np.testing.assert_allclose(r.line_first_xy[0, 0], [80.0, 10.0], atol=1e-6)   # straight down the plane
        out[mu] = r.line_ecmax[0, 0]
    assert out[0.2] > out[0.4]
    with pytest.raises(InputError, match="mu_roll"):
        simulate(surf, Zones(None, {1: SoilParams(0.3, "disc", {"mu_roll": -1.0})}), rel, law, 1)


def test_rolling_takes_off_where_the_terrain_falls_away():
    # 5 deg bench ending in a 60 deg drop: a rolling boulder flies off the edge and lands far below
    surf, _ = _dem(lambda X, Y: np.where(X < 30, 60.0 - 0.0875 * X, 60.0 - 0.0875 * 30 - 1.73 * (X - 30)),
                   n=(60, 20))
    rel = Release(points=[[5.0, 10.3]], velocity=(16.0, 0.0, -1.4), fall_height=0.0, volume=("fixed", 0.5))
    r = simulate(surf, Zones.uniform(SoilParams(0.3, "disc")), rel, ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0), 1,
                 seed=0, deviation=False, record_paths=1)
    imp = r.impacts
    assert imp.rolled.iloc[0]
    later = imp[imp.x > 31.0]
    assert len(later) and abs(later.Vin_n.iloc[0]) > 2.0                      # a real landing after a flight
    kinds = r.paths.kind.to_numpy()
    assert 3 in kinds and 1 in kinds


def test_release_off_the_terrain_or_on_a_hole_is_an_input_error():
    surf, spec = _dem(lambda X, Y: 50.0 - 0.5 * X)
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    with pytest.raises(InputError, match=r"release\.points.*terrain x in \[0\.5, 59\.5\]"):
        simulate(surf, zones, Release(points=[[80.0, 10.0]]), ClassicalBounceLaw(), 5)
    with pytest.raises(InputError, match=r"release\.polygons"):
        simulate(surf, zones, Release(polygons=[np.array([[50, 5], [70, 5], [70, 9], [50, 9]], float)]),
                 ClassicalBounceLaw(), 5)
    Z = 50.0 - 0.5 * np.meshgrid(*spec.centres())[0]
    Z[10:20, 5:15] = np.nan
    holed = surface_from_dem(Raster(Z, spec))
    with pytest.raises(InputError, match=r"release\.points.*nodata hole"):
        simulate(holed, zones, Release(points=[[10.0, 15.0]]), ClassicalBounceLaw(), 5)


def test_boulders_falling_through_a_hole_are_counted():
    spec = GridSpec(0.0, 0.0, 1.0, 1.0, 80, 30)
    X, Y = np.meshgrid(*spec.centres())
    Z = 60.0 - 0.7 * X
    Z[:, 30:40] = np.nan                                                      # a nodata band across the slope
    surf = surface_from_dem(Raster(Z, spec))
    rel = Release(points=[[5.0, 15.0]], fall_height=1.0, volume=("fixed", 0.5))
    r = simulate(surf, Zones.uniform(SoilParams(0.3, "disc")), rel, default_test_law(), 50, seed=3)
    counts = r.reason_counts()
    assert sum(counts.values()) == 50 and counts.get("hole", 0) > 0
    hole = r.reason_names() == "hole"
    # the end point is where the centre reaches the floor level (lowest vertex - 1 m) under the hole
    assert np.all(r.stop_position[hole, 0] > 28) and np.allclose(r.stop_position[hole, 2], surf.z_min - 1.0)


def _bytes(r):
    parts = [r.reason, r.stop_position, r.stop_time, r.n_impacts, r.max_energy, r.line_hmax, r.line_ecmax,
             r.pass_count, r.impacts.to_numpy(float), r.cell_records.to_numpy(float), r.paths.to_numpy(float)]
    return b"".join(np.ascontiguousarray(p).tobytes() for p in parts)


def _slope_case():
    surf, _ = _dem(lambda X, Y: np.where(X < 60, (60 - X) * np.tan(np.radians(35)), 0.0) +
                   0.2 * np.sin(X) * np.cos(0.7 * Y), n=(120, 40))
    rel = Release(points=[[4.0, 20.0]], volume=("normal", 0.8, 0.15), fall_height=3.0)
    return surf, Zones.uniform(SoilParams(0.3, "disc")), rel, [[[40.0, 0.0], [40.0, 40.0]]]


def test_dask_local_cluster_gives_the_same_bytes():
    distributed = pytest.importorskip("distributed")
    surf, zones, rel, lines = _slope_case()
    kw = dict(lines=lines, record_paths=5, chunk_size=23)
    local = simulate(surf, zones, rel, default_test_law(), 60, seed=5, **kw)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as lc, \
            distributed.Client(lc) as client:
        remote = simulate(surf, zones, rel, default_test_law(), 60, seed=5, scheduler=client, **kw)
        by_address = simulate(surf, zones, rel, default_test_law(), 60, seed=5, scheduler=lc.scheduler_address,
                              workers=1, **kw)
    assert _bytes(local) == _bytes(remote) == _bytes(by_address)
    assert remote.settings["scheduler"].startswith(("inproc://", "tcp://"))
    with pytest.raises(InputError, match="scheduler"):
        simulate(surf, zones, rel, default_test_law(), 2, scheduler=42)


def test_extensions_validate_their_fields():
    with pytest.raises(InputError, match=r"air_drag\.drag_coefficient.*\(0, 2\]"):
        AirDrag(0.0)
    with pytest.raises(InputError, match=r"forest\.energy_loss"):
        Forest(((0, 0), (1, 0), (1, 1)), 300, energy_loss=1.5)
    with pytest.raises(InputError, match=r"forest\.polygon"):
        Forest(((0, 0), (1, 0)), 300)
    with pytest.raises(InputError, match=r"zone_dissipation\.factor.*\[0, 1\)"):
        ZoneDissipation(1, 1.0)
    with pytest.raises(InputError, match="one entry per zone"):
        Extensions(zone_dissipation=(ZoneDissipation(1, 0.1), ZoneDissipation(1, 0.2)))
    surf, zones, rel, _ = _slope_case()
    with pytest.raises(InputError, match=r"zone_dissipation\.zone"):
        simulate(surf, zones, rel, default_test_law(), 2, extensions=Extensions(zone_dissipation=(ZoneDissipation(7, 0.1),)))
    with pytest.raises(InputError, match="engine"):
        simulate(surf, zones, rel, default_test_law(), 2, engine="numpy", extensions=Extensions(AirDrag(1.0)))


_TRIANGLE = ((0, 0), (1, 0), (1, 1))


@pytest.mark.parametrize("make, message", [
    (lambda: AirDrag(0.0), "air_drag.drag_coefficient = 0.0 is not allowed: expected a number in (0, 2]"),
    (lambda: AirDrag(1.0, air_density=float("nan")),
     "air_drag.air_density = nan is not allowed: expected a number in (0, 2] [kg/m^3]"),
    (lambda: Forest(_TRIANGLE, 0), "forest.stem_density = 0 is not allowed: expected a number in (0, 100000] "
                                   "[stems/ha]"),
    (lambda: Forest(_TRIANGLE, 300, mean_dbh="0.3"),
     "forest.mean_dbh = '0.3' is not allowed: expected a number in (0, 5] [m]"),
    (lambda: Forest(_TRIANGLE, 300, tree_height=150.0),
     "forest.tree_height = 150.0 is not allowed: expected a number in (0, 100] [m]"),
    (lambda: ZoneDissipation(1, True), "zone_dissipation.factor = True is not allowed: expected a number in [0, 1)"),
    (lambda: roughen_terrain(_flat_raster(), -0.1, 5.0, seed=1),
     "amplitude = -0.1 is not allowed: expected a number in [0, 100] [m]"),
    (lambda: roughen_terrain(_flat_raster(), 0.5, float("inf"), seed=1),
     "correlation_length = inf is not allowed: expected a number in (0, 100000] [m]"),
    (lambda: roughen_terrain(_flat_raster(), 0.5, 5.0, seed=-1), "seed = -1 is not allowed: expected an integer >= 0"),
])
def test_extension_range_errors_say_the_key_the_value_and_the_range(make, message):
    with pytest.raises(InputError) as err:
        make()
    assert str(err.value) == message


def _flat_raster():
    return Raster(np.zeros((8, 8)), GridSpec(0.0, 0.0, 1.0, 1.0, 8, 8))


def test_extensions_off_are_byte_identical_and_each_has_its_effect():
    surf, zones, rel, lines = _slope_case()
    law = default_test_law()
    n = 300
    base = simulate(surf, zones, rel, law, n, seed=9, lines=lines, record_paths=0)
    off = simulate(surf, zones, rel, law, n, seed=9, lines=lines, record_paths=0,
                   extensions=Extensions(zone_dissipation=(ZoneDissipation(0, 0.0),)))
    assert _bytes(base) == _bytes(off)
    x_base = np.median(base.stop_position[:, 0])
    # forest on 20 .. 50 m: energies drop inside, fewer boulders beyond
    poly = ((20.0, -1.0), (50.0, -1.0), (50.0, 41.0), (20.0, 41.0))
    fo = simulate(surf, zones, rel, law, n, seed=9, lines=lines, record_paths=0,
                  extensions=Extensions(forests=(Forest(poly, 1500.0, mean_dbh=0.4, energy_loss=0.5),)))
    assert np.nanmean(fo.line_ecmax) < 0.7 * np.nanmean(base.line_ecmax)
    assert np.mean(fo.stop_position[:, 0]) < np.mean(base.stop_position[:, 0])
    # zone dissipation in a zone raster covering x in [20, 60)
    spec = surf.buckets
    zr = np.ones((spec.nrows, spec.ncols))
    xc, _ = spec.centres()
    zr[:, (xc >= 20) & (xc < 60)] = 2
    z2 = Zones(Raster(zr, spec), {1: SoilParams(0.3, "disc"), 2: SoilParams(0.3, "disc")})
    b2 = simulate(surf, z2, rel, law, n, seed=9, lines=lines, record_paths=0)
    np.testing.assert_array_equal(b2.stop_position, base.stop_position)       # same soils: same run
    zd = simulate(surf, z2, rel, law, n, seed=9, lines=lines, record_paths=0,
                  extensions=Extensions(zone_dissipation=(ZoneDissipation(2, 0.3),)))
    assert np.nanmean(zd.line_ecmax) < 0.8 * np.nanmean(base.line_ecmax)
    assert np.median(zd.stop_position[:, 0]) < x_base
    assert zd.settings["extensions"]["zone_dissipation"] == [{"zone": 2, "factor": 0.3}]


def test_air_drag_takes_the_drag_work_from_the_landing_speed():
    # one flight onto a plane: 0.5 m |v_in|^2 = 0.5 m |v_free|^2 - m k int |v|^3 dt along the parabola,
    # k = 0.5 rho C_d pi R^2 / m (integral done numerically here, closed form in the kernel); and the
    # correction is close to the exact drag ODE
    from scipy.integrate import solve_ivp
    surf, _ = _dem(lambda X, Y: 10.0 - 0.3 * X, n=(80, 20))
    rel = Release(points=[[5.0, 10.0]], velocity=(12.0, 0.0, 6.0), fall_height=2.0, volume=("fixed", 0.1))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    law = ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0)
    free = simulate(surf, zones, rel, law, 1, seed=0, max_impacts=1, deviation=False)
    drag = simulate(surf, zones, rel, law, 1, seed=0, max_impacts=1, deviation=False,
                    extensions=Extensions(air_drag=AirDrag(1.0, 1.2)))
    f, d = free.impacts.iloc[0], drag.impacts.iloc[0]
    assert f.t == d.t and f.x == d.x                                         # same parabola (documented)
    T = f.t
    t = np.linspace(0.0, T, 20001)
    sp = np.hypot(12.0, 6.0 - G * t)
    W = np.sum(0.5 * (sp[1:] ** 3 + sp[:-1] ** 3) * np.diff(t))
    R, m = free.radius[0], free.mass[0]
    k = 0.5 * 1.2 * 1.0 * np.pi * R ** 2 / m
    vf = f[["vin_x", "vin_y", "vin_z"]].to_numpy(float)
    vd = d[["vin_x", "vin_y", "vin_z"]].to_numpy(float)
    fac = np.sqrt(1 - 2 * k * W / (vf ** 2).sum())
    np.testing.assert_allclose(vd, vf * fac, rtol=1e-6)
    ode = solve_ivp(lambda t_, y: [-k * np.hypot(y[0], y[1]) * y[0], -G - k * np.hypot(y[0], y[1]) * y[1]],
                    (0, T), [12.0, 6.0], rtol=1e-10, atol=1e-12)
    loss_exact = 1 - np.hypot(*ode.y[:, -1]) / np.linalg.norm(vf[[0, 2]])
    assert abs((1 - fac) - loss_exact) < 0.2 * loss_exact and 0.002 < loss_exact < 0.02


def test_air_drag_shortens_the_runout_slightly():
    surf, zones, _, lines = _slope_case()
    law = ClassicalBounceLaw(0.5, 0.05, 0.85, 0.05)
    rel = Release(points=[[4.0, 20.0]], volume=("fixed", 0.1), fall_height=3.0)
    base = simulate(surf, zones, rel, law, 400, seed=9, lines=lines, record_paths=0)
    drag = simulate(surf, zones, rel, law, 400, seed=9, lines=lines, record_paths=0,
                    extensions=Extensions(air_drag=AirDrag(2.0)))
    x0, x1 = base.stop_position[:, 0].mean(), drag.stop_position[:, 0].mean()
    e0, e1 = base.max_energy.mean(), drag.max_energy.mean()
    assert x1 < x0 and x1 > x0 - 0.1 * (x0 - 4.0)
    assert e1 < e0 and e1 > 0.9 * e0


def test_forest_hits_follow_the_rate_on_a_flat_roll():
    # a boulder rolling through a dense stand on flat ground: loses energy in steps (tree hits), and
    # the same seed gives the same hits
    surf, _ = _dem(lambda X, Y: 0.0 * X, n=(200, 20))
    rel = Release(points=[[2.0, 10.0]], velocity=(15.0, 0.0, 0.0), fall_height=0.0, volume=("fixed", 0.5))
    ext = Extensions(forests=(Forest(((0, 0), (200, 0), (200, 20), (0, 20)), 2000.0, energy_loss=0.3),))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    law = ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0)
    a = simulate(surf, zones, rel, law, 40, seed=2, extensions=ext, mu_roll=0.05, deviation=False)
    b = simulate(surf, zones, rel, law, 40, seed=2, extensions=ext, mu_roll=0.05, deviation=False)
    free = simulate(surf, zones, rel, law, 40, seed=2, mu_roll=0.05, deviation=False)
    np.testing.assert_array_equal(a.stop_position, b.stop_position)
    assert np.median(a.stop_position[:, 0]) < 0.6 * np.median(free.stop_position[:, 0])
    assert np.std(a.stop_position[:, 0]) > 0.5                               # random hits, not a fixed loss


def test_roughen_terrain_same_seed_same_field_and_polygon():
    spec = GridSpec(0.0, 0.0, 1.0, 1.0, 120, 80)
    flat = Raster(np.zeros((80, 120)), spec)
    a = roughen_terrain(flat, 0.5, 5.0, seed=3)
    b = roughen_terrain(flat, 0.5, 5.0, seed=3)
    c = roughen_terrain(flat, 0.5, 5.0, seed=4)
    assert isinstance(a, Raster) and a.spec == spec
    np.testing.assert_array_equal(a.data, b.data)
    assert not np.array_equal(a.data, c.data)
    assert 0.3 < a.data.std() < 0.7
    # correlated over ~l: neighbours close, far cells independent
    assert np.corrcoef(a.data[:, :-1].ravel(), a.data[:, 1:].ravel())[0, 1] > 0.9
    surf = surface_from_dem(flat)
    s = roughen_terrain(surf, 0.5, 5.0, seed=3, polygon=((0, 0), (60, 0), (60, 80), (0, 80)))
    assert type(s) is type(surf) and s.n_triangles == surf.n_triangles
    moved = s.vertices[:, 2] != 0
    assert moved[s.vertices[:, 0] < 59].all() and not moved[s.vertices[:, 0] > 61].any()
    with pytest.raises(InputError, match="correlation_length"):
        roughen_terrain(flat, 0.5, 0.0, seed=1)


SCEN = """
[terrain]
path = "{dem}"

[zones.soils.1]
R_m = 0.3
mu_roll = 0.35

[release]
points = [[5.0, 15.0]]
volume = 0.5
fall_height = 2.0

[bounce]
law = "classical"

[simulation]
n_boulders = 20
seed = 4

{ext}
"""


def _scenario(tmp_path, ext):
    from rockpipe.trajectory import load_scenario, write_esri_ascii
    spec = GridSpec(0.0, 0.0, 1.0, 1.0, 60, 30)
    X, _ = np.meshgrid(*spec.centres())
    write_esri_ascii(tmp_path / "dem.asc", Raster(40.0 - 0.6 * X, spec))
    f = tmp_path / "s.toml"
    f.write_text(SCEN.format(dem=tmp_path / "dem.asc", ext=ext))
    return load_scenario(f)


@pytest.mark.parametrize("old, new, message", [
    ("fall_height = 2.0", "fall_height = -1.0",
     "release.fall_height = -1.0 is not allowed: expected a number in [0, 1000] [m]"),
    ("volume = 0.5", "volume = 0", "release.volume = 0 is not allowed: expected a number > 0 [m^3] "
                                   "(or a table {distribution = ...})"),
    ("volume = 0.5", 'volume = { distribution = "uniform", min = 0.1, max = 2e5 }',
     "release.volume.max = 200000.0 is not allowed: expected a number in (0, 100000] [m^3]"),
    ("seed = 4", "seed = -4", "simulation.seed = -4 is not allowed: expected an integer in [0, 9223372036854775807]"),
    ("n_boulders = 20", "n_boulders = 2.5",
     "simulation.n_boulders = 2.5 is not allowed: expected an integer in [1, 10000000]"),
    ("seed = 4", "seed = 4\nvn_min = 0", "simulation.vn_min = 0 is not allowed: expected a number in (0, 100] [m/s]"),
    ("seed = 4", "seed = 4\nmax_impacts = 0", "simulation.max_impacts = 0 is not allowed: expected an integer >= 1"),
    ('law = "classical"', 'law = "classical"\nR_n = { mean = 1.5, sd = 0.1 }',
     "bounce.R_n.mean = 1.5 is not allowed: expected a number in [0, 1]"),
    ("seed = 4", "seed = 4\n[outputs]\npercentiles = [50, 100]",
     "outputs.percentiles[1] = 100 is not allowed: expected a number in (0, 100)"),
    ("seed = 4", "seed = 4\n[extensions.air_drag]\ndrag_coefficient = 3.0",
     "extensions.air_drag.drag_coefficient = 3.0 is not allowed: expected a number in (0, 2]"),
    ("volume = 0.5", 'volume = { distribution = "uniform", min = 2.0, max = 1.0 }',
     "release.volume.max = 1.0 is not allowed: expected a number in (2.0, 100000] [m^3] (above release.volume.min)"),
    ("fall_height = 2.0", "fall_height = 2.0\nvelocity = [0.0, 250.0, 0.0]",
     "release.velocity[1] = 250.0 is not allowed: expected a number in [-200, 200] [m/s]"),
    ("fall_height = 2.0", "fall_height = 2.0\nvelocity = [1.0, 2.0]",
     "release.velocity = [1.0, 2.0] is not allowed: expected a list of 3 values, each a number in [-200, 200] [m/s]"),
    ("seed = 4", "seed = 4\n[outputs]\npercentiles = 50",
     "outputs.percentiles = 50 is not allowed: expected a non-empty list, each a number in (0, 100)"),
    ('law = "classical"', 'law = "matrix"\n[[bounce.nodes]]\nrb_rm = 1.0\nM_a = [0.7, 0, 0, 0, -0.35, 0, 0, 0, 11.0]\n'
                          'Sigma_a_sd = [0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03]',
     "bounce.nodes[0].M_a[8] = 11.0 is not allowed: expected a number in [-10, 10]"),
    ('law = "classical"', 'law = "matrix"\n[[bounce.nodes]]\nrb_rm = 1.0\nM_a = [0.7, 0, 0, 0, -0.35, 0, 0, 0, 0.3]\n'
                          'Sigma_a_sd = [-0.1, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03]',
     "bounce.nodes[0].Sigma_a_sd[0] = -0.1 is not allowed: expected a number in [0, 10] (standard deviations)"),
])
def test_scenario_range_errors_say_the_key_the_value_and_the_range(tmp_path, old, new, message):
    from rockpipe.trajectory import load_scenario
    _scenario(tmp_path, "")                                   # writes dem.asc and a valid s.toml
    text = (tmp_path / "s.toml").read_text()
    assert old in text
    (tmp_path / "bad.toml").write_text(text.replace(old, new, 1))
    with pytest.raises(InputError) as err:
        load_scenario(tmp_path / "bad.toml")
    assert str(err.value) == message


def test_scenario_extensions_table(tmp_path):
    sc = _scenario(tmp_path, """[extensions.air_drag]
drag_coefficient = 0.8

[[extensions.forests]]
polygon = [[20.0, 0.0], [40.0, 0.0], [40.0, 30.0], [20.0, 30.0]]
stem_density = 400

[[extensions.zone_dissipation]]
zone = 1
factor = 0.2
""")
    ext = sc.simulate_kwargs["extensions"]
    assert ext.air_drag == AirDrag(0.8) and ext.forests[0].stem_density == 400
    assert ext.zone_dissipation == (ZoneDissipation(1, 0.2),)
    surf, zones, rel, law, lines = sc.load()
    assert zones.soils[0].extra["mu_roll"] == 0.35
    r = simulate(surf, zones, rel, law, sc.n_boulders, sc.seed, **sc.simulate_kwargs)
    assert sum(r.reason_counts().values()) == 20 and r.settings["extensions"]["air_drag"]["drag_coefficient"] == 0.8
    for bad, key in (("[extensions.air_drag]\ndrag_coefficient = 3.0", r"extensions\.air_drag\.drag_coefficient"),
                     ("[[extensions.zone_dissipation]]\nzone = 5\nfactor = 0.1", r"zone_dissipation\[0\]\.zone"),
                     ("[extensions.wind]\nspeed = 3", r"extensions\.wind"),
                     ("[[extensions.forests]]\npolygon = [[0, 0], [1, 1]]\nstem_density = 3",
                      r"extensions\.forests\[0\]\.polygon")):
        with pytest.raises(InputError, match=key):
            _scenario(tmp_path, bad)


def test_cli_takes_a_scheduler_address():
    import argparse

    from rockpipe.trajectory.cli import add_parser
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="cmd"))
    a = ap.parse_args(["trajectory", "run", "s.toml", "--out", "o", "--scheduler", "tcp://127.0.0.1:8786"])
    assert a.scheduler == "tcp://127.0.0.1:8786"


@pytest.mark.slow
def test_benchmark_slope_has_no_tunnelling_and_no_step_limit():
    # 10,000 boulders on the benchmark slope (no nodata): nobody may fall through the surface ("hole") or
    # run into the step limit; a takeoff next to a vertex once started flights 1 mm under the terrain
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location("bench_trajectory", Path(__file__).parents[1] / "benchmarks" /
                                                  "bench_trajectory.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    surf, zones, rel, law, lines = bench.setup()
    r = simulate(surf, zones, rel, law, 10_000, seed=0, lines=lines, record_paths=0, record_impacts=0)
    counts = r.reason_counts()
    assert set(counts) <= {"stopped", "left_terrain"} and sum(counts.values()) == 10_000
    left = r.reason_names() == "left_terrain"
    ys = r.stop_position[left, 1]
    assert np.all((ys < 1.0) | (ys > 99.0) | (r.stop_position[left, 0] > 569.0))   # only over the grid's edge
    assert 100 < r.n_impacts.mean() < 300


# ------------------------------------------------------------------ follow-ups: rolling from rest, mesh borders
@pytest.mark.parametrize("engine", ["numba", "numpy"])
@pytest.mark.parametrize("angle", [26.0, 30.0])
@pytest.mark.parametrize("velocity", [(0.0, 0.0, 0.0), (-0.3, 0.1, 0.0)])
def test_a_boulder_released_almost_at_rest_on_a_steep_plane_rolls_from_rest(engine, angle, velocity):
    # tan(angle) > mu_roll: from rest it accelerates at a = 5/7 g (sin - mu cos), so v = sqrt(2 s a) after a
    # distance s along the slope. (-0.3, 0.1, 0) starts slightly uphill and across the slope: its along-track
    # speed reaches zero within a centimetre and, before the fix, the next lateral turning point on the same
    # plane was taken for a pit ("stopped" at the release)
    mu = 0.3
    surf = _plane(angle, n=(100, 20))
    rel = Release(points=[[20.37, 10.61]], velocity=velocity, fall_height=0.0, volume=("fixed", 0.03))
    r = simulate(surf, Zones.uniform(SoilParams(0.1, "disc")), rel, ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0), 1,
                 seed=0, engine=engine, mu_roll=mu, deviation=False, lines=[[[80.0, 0.0], [80.0, 20.0]]])
    assert r.reason_names()[0] == "left_terrain" and r.stop_position[0, 0] > 99.0
    assert r.n_impacts[0] == 1                                                # one contact, then rolling
    th = np.radians(angle)
    a = 5.0 / 7.0 * G * (np.sin(th) - mu * np.cos(th))
    s = (80.0 - 20.37) / np.cos(th)
    v_line = np.sqrt(2.0 * r.line_ecmax[0, 0] / r.mass[0])
    # the 1 mm drop of the release (onset speed ~0.05 m/s) and the centimetre uphill: < 3e-4 of v
    assert v_line == pytest.approx(np.sqrt(2.0 * s * a), rel=1e-3)
    assert r.line_hmax[0, 0] == 0.0


@pytest.mark.parametrize("velocity", [(0.0, 0.0, 0.0), (-0.3, 0.1, 0.0)])
def test_a_boulder_released_at_rest_on_a_gentle_plane_stays(velocity):
    # tan 10 deg = 0.18 < mu_roll 0.3: friction holds, the boulder stops where it was set down
    surf = _plane(10.0, n=(100, 20))
    rel = Release(points=[[20.37, 10.61]], velocity=velocity, fall_height=0.0, volume=("fixed", 0.03))
    r = simulate(surf, Zones.uniform(SoilParams(0.1, "disc")), rel, ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0), 1,
                 seed=0, mu_roll=0.3, deviation=False)
    assert r.reason_names()[0] == "stopped"
    assert np.hypot(*(r.stop_position[0, :2] - [20.37, 10.61])) < 0.05


def test_a_boulder_in_a_v_shaped_valley_still_rests_in_the_pit():
    # two 25 deg facets meeting at x = 30.5 (a row of vertices): the boulder rolls across the axis, turns,
    # rolls back...; the concave crossings absorb energy until two turning points on either side are closer
    # than its radius: it rests in the pit (two facets, each one's fall line leading back to the other)
    t = np.tan(np.radians(25.0))
    surf, _ = _dem(lambda X, Y: 50.0 + t * np.abs(X - 30.5), n=(61, 20))
    rel = Release(points=[[24.3, 10.4]], fall_height=0.0, volume=("fixed", 0.5))
    r = simulate(surf, Zones.uniform(SoilParams(0.3, "disc")), rel, ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0), 1,
                 seed=0, mu_roll=0.3, deviation=False, max_steps=20_000)
    assert r.reason_names()[0] == "stopped"
    assert abs(r.stop_position[0, 0] - 30.5) < r.radius[0]
    assert r.n_steps[0] < 20_000


def _grid_mesh(nx, ny, h, z, keep=None, rot=0.0):
    """Vertices and triangles of a regular nx x ny vertex grid (spacing h [m]) rotated by ``rot`` [deg] about
    the origin, heights z(u, v) of the unrotated coordinates; ``keep(u, v)`` of the triangle centroids."""
    u, v = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h)
    u, v = u.ravel(), v.ravel()
    c, s_ = np.cos(np.radians(rot)), np.sin(np.radians(rot))
    verts = np.column_stack([c * u - s_ * v, s_ * u + c * v, z(u, v)])
    q = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    tris = np.concatenate([np.column_stack([q, q + 1, q + nx + 1]), np.column_stack([q, q + nx + 1, q + nx])])
    if keep is not None:
        cu, cv = u[tris].mean(1), v[tris].mean(1)
        tris = tris[keep(cu, cv)]
    return verts, tris


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".vtu"])
def test_leaving_across_the_outer_border_of_a_mesh_is_left_terrain(tmp_path, suffix):
    # a 30 x 10 m plane falling 30 deg along u, rotated 45 deg: its xy box is much larger than the mesh, so
    # the floor points past the downhill border lie inside the box (formerly reported as "hole")
    import meshio

    from rockpipe.trajectory.terrain import read_mesh
    t = np.tan(np.radians(30.0))
    verts, tris = _grid_mesh(31, 11, 1.0, lambda u, v: 40.0 - t * u, rot=45.0)
    meshio.write(tmp_path / f"plane{suffix}", meshio.Mesh(verts, [("triangle", tris)]))
    surf = read_mesh(tmp_path / f"plane{suffix}")
    assert len(surf.outer_boundaries) == 1
    c, s_ = np.cos(np.radians(45.0)), np.sin(np.radians(45.0))
    start = [c * 3.3 - s_ * 5.2, s_ * 3.3 + c * 5.2]
    rel = Release(points=[start], fall_height=0.5, volume=("fixed", 0.1))
    r = simulate(surf, Zones.uniform(SoilParams(0.2, "disc")), rel, default_test_law(), 20, seed=1)
    names = r.reason_names()
    assert "hole" not in names and (names == "left_terrain").sum() >= 15
    p = r.stop_position[names == "left_terrain"]
    v = surf.vertices
    at_floor = np.isclose(p[:, 2], surf.z_min - 1.0)
    inside_box = ((p[:, 0] > v[:, 0].min()) & (p[:, 0] < v[:, 0].max()) & (p[:, 1] > v[:, 1].min())
                  & (p[:, 1] < v[:, 1].max()))
    assert (at_floor & inside_box).sum() >= 10                               # the case the old rule got wrong
    assert not surf.within_outer_boundary(p[:, 0], p[:, 1]).any()


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_falling_through_an_inner_gap_of_a_mesh_is_a_hole(engine):
    # the same kind of plane (not rotated) with a 15 x 6 m gap of missing triangles across the fall line: an
    # inner boundary loop, so boulders rolling into it are "hole"; their floor points are inside the gap
    t = np.tan(np.radians(30.0))
    gap = lambda u, v: (u > 12) & (u < 27) & (v > 2) & (v < 8)              # noqa: E731
    verts, tris = _grid_mesh(31, 11, 1.0, lambda u, v: 40.0 - t * u, keep=lambda u, v: ~gap(u, v))
    surf = surface_from_mesh(verts, tris)
    loops = boundary_loops(verts, tris)
    assert len(loops) == 2 and len(surf.outer_boundaries) == 1               # the outline and the gap
    rel = Release(points=[[3.3, 5.2]], fall_height=0.0, volume=("fixed", 0.1))
    r = simulate(surf, Zones.uniform(SoilParams(0.2, "disc")), rel, ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0), 5,
                 seed=2, engine=engine, deviation=False)
    names = r.reason_names()
    assert (names == "hole").all()
    p = r.stop_position
    assert gap(p[:, 0], p[:, 1]).all() and np.allclose(p[:, 2], surf.z_min - 1.0)
    assert surf.within_outer_boundary(p[:, 0], p[:, 1]).all()
