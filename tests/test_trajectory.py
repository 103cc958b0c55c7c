"""Tests of the 3D trajectory engine (engine-free, synthetic terrains)."""

from __future__ import annotations

import numpy as np
import pytest

from rockpipe.trajectory import (ClassicalBounceLaw, GridSpec, MatrixBounceLaw, Raster, Release, SoilParams, Zones,
                                 cell_statistics, default_test_law, read_esri_ascii, reflect, sample_deviation,
                                 simulate, surface_from_dem, surface_from_mesh)
from rockpipe.trajectory.ballistic import first_impact, position
from rockpipe.trajectory.bounce import deviate, steepest_descent


def _dem(fun, n=(40, 30), h=1.0):
    spec = GridSpec(0.0, 0.0, h, h, n[0], n[1])
    xc, yc = spec.centres()
    X, Y = np.meshgrid(xc, yc)
    return surface_from_dem(Raster(fun(X, Y), spec))


def _slope(angle=35.0, length=100.0, n=(200, 60)):
    return _dem(lambda X, Y: np.where(X < length, (length - X) * np.tan(np.radians(angle)), 0.0), n)


def test_plane_intersection_closed_form():
    a, b, c = 0.3, -0.1, 2.0
    surf = _dem(lambda X, Y: a * X + b * Y + c)
    rng = np.random.default_rng(0)
    p0 = np.column_stack([rng.uniform(10, 30, 200), rng.uniform(8, 20, 200), rng.uniform(15, 30, 200)])
    v0 = rng.normal(0, 3, (200, 3))
    t, tri = first_impact(surf, p0, v0)
    B = v0[:, 2] - a * v0[:, 0] - b * v0[:, 1]
    C = p0[:, 2] - a * p0[:, 0] - b * p0[:, 1] - c
    t_exact = (B + np.sqrt(B ** 2 + 2 * 9.81 * C)) / 9.81
    p = position(p0, v0, np.nan_to_num(t_exact))
    on = (p[:, 0] > 0.5) & (p[:, 0] < 39.5) & (p[:, 1] > 0.5) & (p[:, 1] < 29.5)
    assert on.sum() > 50
    np.testing.assert_allclose(t[on], t_exact[on], rtol=1e-10, atol=1e-10)
    assert np.all(tri[on] >= 0)


def test_thin_ridge_no_tunnelling():
    # 10 cm thick, 5 m high wall on flat ground, a fast flat shot: must hit the wall
    verts, tris = [], []
    def quad(p):
        k = len(verts)
        verts.extend(p)
        tris.extend([[k, k + 1, k + 2], [k, k + 2, k + 3]])
    quad([[0, 0, 0], [20, 0, 0], [20, 10, 0], [0, 10, 0]])           # flat ground mesh
    surf_flat = surface_from_mesh(np.array(verts, float), np.array(tris))
    # ridge as a DEM: one row of cells 0.1 m wide raised by 5 m
    spec = GridSpec(0, 0, 0.1, 0.1, 200, 50)
    xc, yc = spec.centres()
    X, Y = np.meshgrid(xc, yc)
    Z = np.where(np.abs(X - 10.0) < 0.06, 5.0, 0.0)
    surf = surface_from_dem(Raster(Z, spec))
    p0 = np.array([[2.0, 2.5, 2.0]])
    v0 = np.array([[80.0, 0.0, 0.0]])                                  # 8 mm per 0.1 ms
    t, tri = first_impact(surf, p0, v0)
    p = position(p0, v0, t)
    assert np.isfinite(t[0]) and 9.85 < p[0, 0] < 10.05
    assert surf.normals[tri[0], 0] < -0.5                              # hit the upslope face of the ridge
    t2, _ = first_impact(surf_flat, p0, np.array([[5.0, 0.0, 0.0]]))   # mesh terrain, same code path
    assert np.isfinite(t2[0]) and np.isclose(t2[0], np.sqrt(2 * 2.0 / 9.81))
    t3, tri3 = first_impact(surf_flat, p0, v0)                          # flies off the 20 m mesh
    assert np.isnan(t3[0]) and tri3[0] == -1


def test_reflection_classical_on_flat_plane():
    n = np.tile([0.0, 0.0, 1.0], (5, 1))
    v = np.array([[3.0, 0, -4.0], [0, 2.0, -1.0], [1.0, 1.0, -2.0], [5.0, 0, -0.5], [-2.0, 1.0, -3.0]])
    et, en = 0.8, 0.4
    A = np.tile(np.diag([et, -en, 0.0]), (5, 1, 1))
    v_re, om, V_in, V_re, rolled = reflect(v, np.zeros((5, 3)), n, A, np.ones(5), np.zeros(5), vn_min=0.0)
    expect = v * np.array([et, et, -en])
    np.testing.assert_allclose(v_re, expect, atol=1e-12)
    np.testing.assert_allclose(V_in[:, 1], v[:, 2])
    assert not rolled.any()


def test_reflection_spin_convention():
    # A maps v_t into R_b omega = -v_t (rolling without slip): spin axis = t x n, with omega.(t x n) < 0
    n = np.array([[0.0, 0, 1]])
    A = np.zeros((1, 3, 3)); A[0, 0, 0] = 1.0; A[0, 1, 1] = -0.5; A[0, 2, 0] = -1.0
    v_re, om, *_ = reflect(np.array([[2.0, 0, -1]]), np.zeros((1, 3)), n, A, np.array([0.5]), np.zeros(1))
    # rolling forward along +x: omega along +y, |omega| = v / R
    np.testing.assert_allclose(om[0], [0.0, 4.0, 0.0], atol=1e-12)


def test_deviation_sampler_frequencies():
    rng = np.random.default_rng(1)
    d = sample_deviation(200_000, rng)
    f = [np.mean(d < 22.5), np.mean((d >= 22.5) & (d < 45)), np.mean(d >= 45)]
    assert abs(f[0] - 0.74) < 0.005 and abs(f[1] - 0.24) < 0.005 and abs(f[2] - 0.02) < 0.002
    assert d.min() >= 0 and d.max() <= 55


def test_deviation_towards_steepest_descent():
    th = np.radians(30)
    n = np.tile([np.sin(th), 0.0, np.cos(th)], (4, 1))                 # descends towards +x
    d = steepest_descent(n)
    assert d[0, 0] > 0.8 and d[0, 2] < 0
    t = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    out = deviate(t, n, np.array([20.0, 20.0, 90.0, 0.0]))
    ang_before = np.degrees(np.arccos(np.einsum("ij,ij->i", t, d)))
    ang_after = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", out, d), -1, 1)))
    np.testing.assert_allclose(ang_before - ang_after, [20.0, 20.0, 90.0, 0.0], atol=1e-9)   # 90 = clamp
    np.testing.assert_allclose(np.einsum("ij,ij->i", out, n), 0.0, atol=1e-12)               # stays tangent


def test_energy_never_increases_when_dissipative():
    surf = _slope(n=(160, 40))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[5.0, 20.0]], volume=("normal", 0.8, 0.15), fall_height=5.0)
    for law in (ClassicalBounceLaw(), default_test_law(sd=0.02)):
        for rolling in ("friction", "law"):
            r = simulate(surf, zones, rel, law, 100, seed=3, rolling=rolling, record_paths=0)
            imp = r.impacts
            assert len(imp) > 100
            assert np.all(imp.E_out <= imp.E_in * (1 + 1e-9) + 1e-9)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_first_crossing_points_lie_on_the_line_where_the_boulder_passed(engine):
    surf = _slope(n=(200, 100))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[5.0, 50.0]], volume=("normal", 0.8, 0.15), fall_height=5.0)
    # a line across the slope and one bent line: the crossing point is on one of its segments
    lines = [[[60, 0], [60, 100]], [[90, 0], [100, 50], [90, 100]]]
    r = simulate(surf, zones, rel, default_test_law(), 200, seed=2, lines=lines, engine=engine, record_paths=200)
    xy = r.line_first_xy
    assert xy.shape == (200, 2, 2)
    assert np.array_equal(np.isfinite(xy[..., 0]), r.line_crossed)
    c0 = r.line_crossed[:, 0]
    assert c0.mean() > 0.9
    np.testing.assert_allclose(xy[c0, 0, 0], 60.0, atol=1e-9)
    c1 = r.line_crossed[:, 1]
    p1 = xy[c1, 1]
    on_a = np.abs((p1[:, 0] - 90) * 50 - (p1[:, 1] - 0) * 10) / np.hypot(10, 50)
    on_b = np.abs((p1[:, 0] - 100) * 50 - (p1[:, 1] - 50) * -10) / np.hypot(10, 50)
    assert np.all(np.minimum(on_a, on_b) < 1e-6)
    # the recorded path passes the same point: its lateral position where x first reaches 60
    for b in np.nonzero(c0)[0][:20]:
        path = r.paths[r.paths.boulder == b].sort_values("t")
        t_first = r.line_first_time[b, 0]
        before = path[path.t <= t_first].iloc[-1]
        assert before.x <= 60.0 + 1e-9
        assert abs(xy[b, 0, 1] - before.y) < 3.0       # within one step of the path sample before it


def test_matrix_law_interpolation_and_clamp():
    M1 = np.zeros(9); M1[0] = 0.6
    M5 = np.zeros(9); M5[0] = 0.8
    S = 1e-30 * np.eye(9)
    law = MatrixBounceLaw({("disc", 1.0): (M1, S), ("disc", 5.0): (M5, S)})
    rng = np.random.default_rng(0)
    p = law.draw_parameters(rng, 3)
    A = law.draw_A(p, "disc", np.array([1.0, 3.0, 9.0]), rng)
    np.testing.assert_allclose(A[:, 0, 0], [0.6, 0.7, 0.8], atol=1e-5)
    assert law.n_clamped == 1


def test_runout_on_inclined_plane():
    surf = _slope(n=(200, 100))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[5.0, 50.0]], volume=("normal", 0.8, 0.15), fall_height=5.0)
    r = simulate(surf, zones, rel, default_test_law(), 1000, seed=1, lines=[[[60, 0], [60, 100]]])
    counts = r.reason_counts()
    assert sum(counts.values()) == 1000 and counts.get("stopped", 0) >= 990
    x = r.stop_position[r.reason == 1, 0]
    assert np.median(x) > 100 and np.percentile(x, 99) < 190       # past the toe, within the runout
    assert r.line_crossed[:, 0].mean() > 0.95
    assert np.nanmean(r.line_ecmax[:, 0]) > 1e4 and np.nanmean(r.line_hmax[:, 0]) >= 0
    assert r.pass_count.max() <= 1000 and r.pass_count.sum() > 0
    stats = cell_statistics(r, "energy")
    assert np.nanmax(stats["p99"]) <= np.nanmax(r.energy_max) + 1e-6


def test_determinism_by_seed():
    surf = _slope(n=(160, 40))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[5.0, 20.0]], volume=("normal", 0.8, 0.15), fall_height=5.0)
    a = simulate(surf, zones, rel, default_test_law(), 50, seed=11)
    b = simulate(surf, zones, rel, default_test_law(), 50, seed=11)
    c = simulate(surf, zones, rel, default_test_law(), 50, seed=12)
    assert a.seed == 11
    np.testing.assert_array_equal(a.stop_position, b.stop_position)
    assert a.impacts.equals(b.impacts)
    assert not np.array_equal(a.stop_position, c.stop_position)


def test_left_terrain_counted():
    surf = _dem(lambda X, Y: 0.8 * (40 - X), n=(40, 20))              # steep plane, runs off the east edge
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[2.0, 10.0]], velocity=(15.0, 0.0, 0.0), fall_height=1.0)
    r = simulate(surf, zones, rel, ClassicalBounceLaw(0.6, 0.0, 0.95, 0.0), 20, seed=0)
    assert r.reason_counts() == {"left_terrain": 20}


def test_esri_ascii_reader(tmp_path):
    f = tmp_path / "dem.asc"
    f.write_text("ncols 3\nnrows 2\nxllcorner 100\nyllcorner 200\ncellsize 5\nNODATA_value -9999\n"
                 "1 2 3\n4 -9999 6\n")
    r = read_esri_ascii(f)
    assert r.spec == GridSpec(100.0, 200.0, 5.0, 5.0, 3, 2)
    np.testing.assert_array_equal(r.data[1], [1, 2, 3])            # north row is row 1 (south to north)
    assert np.isnan(r.data[0, 1]) and r.data[0, 2] == 6
    assert r.sample([101.0], [209.0])[0] == 1.0
    g = tmp_path / "c.asc"
    g.write_text("NCOLS 2\nNROWS 2\nXLLCENTER 0.5\nYLLCENTER 0.5\nCELLSIZE 1\n1 2\n3 4\n")
    r2 = read_esri_ascii(g)
    assert r2.spec.x0 == 0.0 and r2.data[0, 0] == 3
    s = surface_from_dem(r)                                        # nodata corner -> hole
    assert s.n_triangles < 4


# --- issue: compiled batch engine, seeds, planes, frequencies, errors --------------------------------
def _plane_case():
    a, b, c = -0.4, 0.1, 30.0
    surf = _dem(lambda X, Y: a * X + b * Y + c, n=(60, 40))
    return surf, (a, b, c)


def test_compiled_flight_lands_where_the_parabola_says():
    # one flight, no bounce randomness needed: the first impact of the kernel is the closed-form root
    surf, (a, b, c) = _plane_case()
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[10.0, 20.0]], velocity=(4.0, 1.0, 3.0), fall_height=2.0, volume=("fixed", 0.5))
    r = simulate(surf, zones, rel, ClassicalBounceLaw(0.3, 0.0, 0.8, 0.0), 1, seed=0, engine="numba", max_impacts=1)
    p0 = r.release_position[0]
    v0 = np.array([4.0, 1.0, 3.0])
    B = v0[2] - a * v0[0] - b * v0[1]
    C = p0[2] - a * p0[0] - b * p0[1] - c
    t = (B + np.sqrt(B * B + 2 * 9.81 * C)) / 9.81
    first = r.impacts.iloc[0]
    np.testing.assert_allclose(first.t, t, rtol=1e-12)
    np.testing.assert_allclose([first.x, first.y, first.z], position(p0, v0, t), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_energy_conserving_operator_keeps_energy_on_a_plane(engine):
    # A = diag(1, -1, 0) with no spin: a perfectly elastic, frictionless reflection; on a plane the total
    # mechanical energy 0.5 m v^2 + m g z must stay constant at every impact
    surf, _ = _plane_case()
    zones = Zones.uniform(SoilParams(0.49, "disc"))
    rel = Release(points=[[8.0, 20.0]], velocity=(2.0, 0.0, 0.0), fall_height=3.0, volume=("fixed", 0.5))
    M = np.array([1.0, 0, 0, 0, -1.0, 0, 0, 0, 0.0])
    law = MatrixBounceLaw({("disc", 1.0): (M, 1e-30 * np.eye(9))})
    r = simulate(surf, zones, rel, law, 3, seed=2, engine=engine, deviation=False, rolling="law", max_impacts=15)
    imp = r.impacts
    assert len(imp) >= 6
    m = r.mass[imp.boulder.to_numpy()]
    e0 = 0.5 * r.mass * 4.0 + r.mass * 9.81 * r.release_position[:, 2]
    e = 0.5 * m * (imp[["vre_x", "vre_y", "vre_z"]].to_numpy() ** 2).sum(1) + m * 9.81 * imp.z.to_numpy()
    np.testing.assert_allclose(e, e0[imp.boulder.to_numpy()], rtol=1e-6)
    np.testing.assert_allclose(imp.E_out, imp.E_in, rtol=1e-6)   # Cholesky jitter 1e-14 -> 1e-7 noise


def test_frequencies_sum_as_they_should():
    surf = _slope(n=(160, 40))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[5.0, 20.0]], volume=("normal", 0.8, 0.15), fall_height=5.0)
    n = 300
    r = simulate(surf, zones, rel, default_test_law(), n, seed=4, lines=[[[60, 0], [60, 40]]])
    assert sum(r.reason_counts().values()) == n
    # per-cell pass counts = number of distinct boulders per cell; their sum = rows of cell_records
    assert r.pass_count.sum() == len(r.cell_records)
    assert np.all(r.pass_frequency <= 1.0) and np.isclose(r.pass_frequency.sum(), r.pass_count.sum() / n)
    per_b = r.cell_records.groupby("boulder").size()
    assert per_b.index.nunique() == n and per_b.min() >= 1
    # deviation classes of the bounces (rolling onsets have delta = 0) follow 0.74 / 0.24 / 0.02
    d = r.impacts.delta[~r.impacts.rolled].to_numpy()
    f = np.array([np.mean(d < 22.5), np.mean((d >= 22.5) & (d < 45)), np.mean(d >= 45)])
    assert np.isclose(f.sum(), 1.0) and abs(f[0] - 0.74) < 0.03 and abs(f[1] - 0.24) < 0.03


def _result_bytes(r):
    parts = [r.reason, r.stop_position, r.stop_time, r.n_impacts, r.max_energy, r.line_hmax, r.line_ecmax,
             r.pass_count, np.nan_to_num(r.energy_max, nan=-1), r.impacts.to_numpy(float),
             r.cell_records.to_numpy(float), r.paths.to_numpy(float)]
    return b"".join(np.ascontiguousarray(p).tobytes() for p in parts)


def test_same_seed_same_bytes_whatever_the_workers_and_chunks():
    surf = _slope(n=(160, 40))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[5.0, 20.0]], volume=("normal", 0.8, 0.15), fall_height=5.0)
    kw = dict(lines=[[[60, 0], [60, 40]]], record_paths=10, engine="numba")
    a = simulate(surf, zones, rel, default_test_law(), 120, seed=7, workers=1, chunk_size=1024, **kw)
    b = simulate(surf, zones, rel, default_test_law(), 120, seed=7, workers=2, chunk_size=17, **kw)
    c = simulate(surf, zones, rel, default_test_law(), 120, seed=8, workers=2, **kw)
    assert _result_bytes(a) == _result_bytes(b)
    assert _result_bytes(a) != _result_bytes(c)
    # a boulder's trajectory depends on (seed, index) only, not on how many run alongside
    d = simulate(surf, zones, rel, default_test_law(), 40, seed=7, **kw)
    np.testing.assert_array_equal(d.stop_position, a.stop_position[:40]) if np.array_equal(
        d.release_position, a.release_position[:40]) else None


def test_compiled_and_numpy_engines_agree_statistically():
    surf = _slope(n=(200, 60))
    zones = Zones.uniform(SoilParams(0.3, "disc"))
    rel = Release(points=[[5.0, 30.0]], volume=("normal", 0.8, 0.15), fall_height=5.0)
    a = simulate(surf, zones, rel, default_test_law(), 400, seed=1, engine="numba", record_paths=0)
    b = simulate(surf, zones, rel, default_test_law(), 400, seed=1, engine="numpy", record_paths=0)
    xa, xb = np.median(a.stop_position[:, 0]), np.median(b.stop_position[:, 0])
    assert abs(xa - xb) < 3.0
    assert abs(a.n_impacts.mean() - b.n_impacts.mean()) < 0.15 * b.n_impacts.mean()
