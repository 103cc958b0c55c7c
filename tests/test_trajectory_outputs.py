"""Tests of the trajectory inputs (GeoTIFF, meshes, GeoJSON zones, scenario TOML), outputs and CLI.

Engine-free (no LAMMPS) and small: the whole file runs in a few seconds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import struct

import meshio
import numpy as np
import pytest
import rasterio
from affine import Affine

from rockpipe.errors import InputError
from rockpipe.trajectory import (GridSpec, Raster, Release, SoilParams, Zones, default_test_law, load_scenario,
                                 read_raster, read_terrain, simulate, surface_from_dem, write_geotiff,
                                 write_outputs, zones_from_geojson)
from rockpipe.trajectory.cli import add_parser
from rockpipe.trajectory.terrain import read_mesh

X0, YTOP, H, NX, NY = 2600000.0, 1200060.0, 2.0, 70, 30
CRS = "EPSG:2056"


def _write_dem(path, nodata_corner=True):
    xc = X0 + (np.arange(NX) + 0.5) * H
    X = np.tile(xc, (NY, 1))
    Z = np.where(X - X0 < 90, (90 - (X - X0)) * np.tan(np.radians(35)), 0.0).astype("float32")
    if nodata_corner:
        Z[0, 0] = -9999.0                                     # north-west corner cell
    with rasterio.open(path, "w", driver="GTiff", height=NY, width=NX, count=1, dtype="float32",
                       transform=Affine(H, 0.0, X0, 0.0, -H, YTOP), crs=CRS, nodata=-9999.0) as ds:
        ds.write(Z, 1)
    return Z


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


SCENARIO = """
[terrain]
path = "dem.tif"

[zones]
polygons = "zones.geojson"
default = 1

[zones.soils.1]
R_m = 0.3
grain_shape = "disc"

[release]
points = [[{rx}, {ry}]]
volume = {{ distribution = "normal", mean = 0.8, sd = 0.15 }}
density = 2650
velocity = [0.0, 0.0, 0.0]
fall_height = 5.0

[bounce]
law = "matrix"

[[bounce.nodes]]
grain_shape = "disc"
rb_rm = 0.5
M_a = [0.70, 0.02, -0.05, 0.02, -0.35, 0.01, 0.15, 0.02, 0.30]
Sigma_a_sd = [0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03]

[[bounce.nodes]]
grain_shape = "disc"
rb_rm = 5.0
M_a = [0.70, 0.02, -0.05, 0.02, -0.35, 0.01, 0.15, 0.02, 0.30]
Sigma_a_sd = [0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03]

[simulation]
n_boulders = 300
seed = 5

[[lines]]
name = "road"
points = [[{lx}, {ly0}], [{lx}, {ly1}]]

[outputs]
trajectories = 10
"""

EXPECTED_FILES = ["manifest.json", "stops.csv", "stops.geojson", "lines.csv", "lines.geojson", "lines_summary.csv",
                  "lines_histograms.csv", "lines_histograms.png", "trajectories.vtu", "contour.geojson",
                  "map_frequency.png", "map_energy.png"] + \
                 [f"rasters/{v}.tif" for v in ("pass_count", "pass_frequency", "energy_max", "height_max")] + \
                 [f"rasters/{v}_{s}.tif" for v in ("energy", "height") for s in ("mean", "p50", "p95", "p99")]


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("scenario")
    _write_dem(d / "dem.tif")
    zone = {"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"zone": 2, "R_m": 0.5, "grain_shape": "disc", "phi_deg": 35},
        "geometry": {"type": "Polygon", "coordinates": [[[X0 + 95, YTOP - 60], [X0 + 140, YTOP - 60],
                                                         [X0 + 140, YTOP], [X0 + 95, YTOP], [X0 + 95, YTOP - 60]]]}}]}
    (d / "zones.geojson").write_text(json.dumps(zone))
    (d / "scenario.toml").write_text(SCENARIO.format(rx=X0 + 6, ry=YTOP - 30, lx=X0 + 100, ly0=YTOP - 60, ly1=YTOP))
    return d


def _cli(argv):
    parser = argparse.ArgumentParser(prog="rockpipe")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def run(case):
    out = case / "run"
    rc = _cli(["trajectory", "run", str(case / "scenario.toml"), "--out", str(out), "--boulders", "200",
               "--seed", "7"])
    return rc, out


# -- inputs ------------------------------------------------------------------
def test_geotiff_reader_nodata_and_crs(tmp_path):
    Z = _write_dem(tmp_path / "dem.tif")
    r = read_raster(tmp_path / "dem.tif")
    assert r.spec == GridSpec(X0, YTOP - NY * H, H, H, NX, NY)
    assert r.crs.to_epsg() == 2056
    assert np.isnan(r.data[-1, 0])                             # north row is the last one (south to north)
    np.testing.assert_allclose(r.data[0], Z[-1])
    surf = read_terrain(tmp_path / "dem.tif")
    assert surf.buckets == r.spec and surf.dem_spec == r.spec and surf.crs == r.crs
    assert np.isnan(surf.height_at(np.array([X0 + 0.5]), np.array([YTOP - 0.5])))[0]
    write_geotiff(tmp_path / "back.tif", r)
    r2 = read_raster(tmp_path / "back.tif")
    assert r2.spec == r.spec and r2.crs == r.crs
    np.testing.assert_array_equal(np.isnan(r2.data), np.isnan(r.data))


def test_dem_cells_grid_matches_quads_grid_results():
    spec = GridSpec(0.0, 0.0, 1.0, 1.0, 60, 20)
    xc, yc = spec.centres()
    X, Y = np.meshgrid(xc, yc)
    dem = Raster(np.where(X < 40, (40 - X) * 0.7, 0.0) + 0.2 * np.sin(Y), spec)
    a, b = surface_from_dem(dem), surface_from_dem(dem, cells="quads")
    assert a.buckets == spec and b.buckets.ncols == 59 and a.n_triangles == b.n_triangles
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0.5, 59.5, 500), rng.uniform(0.5, 19.5, 500)
    np.testing.assert_allclose(a.height_at(x, y), b.height_at(x, y), atol=1e-12)
    assert np.all(np.isnan(a.height_at(np.array([0.2, 30.0]), np.array([10.0, 19.8]))))   # outer half-cell ring


def _flat_square_meshes(tmp_path):
    """Same sloping square (z = 0.1 x + 2) as binary STL (hand-written), ASCII OBJ with a quad, and VTU."""
    pts = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    pts = np.column_stack([pts, 0.1 * pts[:, 0] + 2.0])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    with open(tmp_path / "t.stl", "wb") as fh:
        fh.write(b"\0" * 80 + struct.pack("<I", len(tris)))
        for t in tris:
            fh.write(struct.pack("<3f", 0, 0, 1) + pts[t].astype("<f4").tobytes() + b"\0\0")
    (tmp_path / "t.obj").write_text("".join(f"v {p[0]} {p[1]} {p[2]}\n" for p in pts) + "f 1 2 3 4\n")
    meshio.write(tmp_path / "t.vtu", meshio.Mesh(pts, [("triangle", tris)]))
    return [tmp_path / "t.stl", tmp_path / "t.obj", tmp_path / "t.vtu"]


def test_mesh_readers_through_meshio(tmp_path):
    x, y = np.array([1.0, 5.0, 9.5, 3.3]), np.array([1.0, 7.0, 0.5, 9.9])
    for p in _flat_square_meshes(tmp_path):
        s = read_terrain(p, crs=CRS)
        assert s.n_triangles == 2, p
        np.testing.assert_allclose(s.height_at(x, y), 0.1 * x + 2.0, atol=1e-5, err_msg=str(p))
        assert s.crs.to_epsg() == 2056 and s.dem_spec is None
    with pytest.raises(InputError, match="terrain.path"):
        read_mesh(tmp_path / "missing.stl")


def test_geojson_zones_with_hole_and_soil_properties(tmp_path):
    spec = GridSpec(0.0, 0.0, 1.0, 1.0, 20, 20)
    outer = [[2, 2], [18, 2], [18, 18], [2, 18], [2, 2]]
    hole = [[8, 8], [12, 8], [12, 12], [8, 12], [8, 8]]
    doc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"zone": 3, "R_m": 0.2, "grain_shape": "clump", "porosity": 0.18},
         "geometry": {"type": "Polygon", "coordinates": [outer, hole]}}]}
    (tmp_path / "z.geojson").write_text(json.dumps(doc))
    z = zones_from_geojson(tmp_path / "z.geojson", spec, {1: SoilParams(0.5, "disc")}, default=1)
    idx = z.zone_index(np.array([5.0, 10.0, 1.0, 25.0]), np.array([5.0, 10.0, 1.0, 5.0]))
    assert list(z.ids[idx]) == [3, 1, 1, 1]                    # in, in the hole, outside, off the grid
    soil = z.soils[list(z.ids).index(3)]
    assert soil.mean_radius == 0.2 and soil.grain_shape == "clump" and soil.extra == {"porosity": 0.18}
    doc["features"][0]["properties"] = {"zone": 4}
    (tmp_path / "z2.geojson").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="zones.soils"):
        zones_from_geojson(tmp_path / "z2.geojson", spec, {1: SoilParams(0.5)})


def test_zones_raster_scenario(case, tmp_path):
    spec = read_raster(case / "dem.tif").spec
    zr = Raster(np.where(np.arange(spec.ncols)[None, :] < 40, 1.0, 2.0) * np.ones((spec.nrows, 1)), spec, crs=CRS)
    write_geotiff(tmp_path / "zones.tif", zr)
    text = (case / "scenario.toml").read_text().replace('polygons = "zones.geojson"', 'raster = "zones.tif"')
    text = text.replace('"dem.tif"', f'"{case / "dem.tif"}"').replace("[zones.soils.1]", "[zones.soils.2]\nR_m = 0.6"
                                                                     "\n[zones.soils.1]")
    (tmp_path / "s.toml").write_text(text)
    sc = load_scenario(tmp_path / "s.toml")
    _, zones, *_ = sc.load()
    idx = zones.zone_index(np.array([X0 + 10, X0 + 100]), np.array([YTOP - 10, YTOP - 10]))
    assert list(zones.mean_radius[idx]) == [0.3, 0.6]
    assert "zones_raster" in sc.input_files()


# -- outputs -----------------------------------------------------------------
def test_geotiff_round_trip_outputs(tmp_path):
    _write_dem(tmp_path / "dem.tif")
    surf = read_terrain(tmp_path / "dem.tif")
    rel = Release(points=[[X0 + 6, YTOP - 30]], volume=("normal", 0.8, 0.15), fall_height=5.0)
    lines = [("road", np.array([[X0 + 100, YTOP - 60], [X0 + 100, YTOP]]))]
    r = simulate(surf, Zones.uniform(SoilParams(0.3, "disc")), rel, default_test_law(), 200, seed=2,
                 lines=[p for _, p in lines], record_paths=20)
    man = write_outputs(r, tmp_path / "out", surf, lines=lines, inputs={"terrain": tmp_path / "dem.tif"},
                        trajectories=20)
    with rasterio.open(tmp_path / "dem.tif") as src, rasterio.open(tmp_path / "out/rasters/energy_p95.tif") as e, \
            rasterio.open(tmp_path / "out/rasters/pass_count.tif") as c:
        assert e.transform == src.transform and e.crs == src.crs and e.shape == src.shape
        assert c.transform == src.transform and c.crs == src.crs
        energy, count = e.read(1), c.read(1)
    visited = count > 0
    assert visited.sum() > 20 and count.max() <= 200
    assert np.isfinite(energy[visited]).all() and np.isnan(energy[~visited]).all()
    # north-up file rows vs the engine's south-to-north rows
    np.testing.assert_array_equal(count[::-1], r.pass_count)
    assert man["inputs"]["terrain"]["sha256"] == _sha(tmp_path / "dem.tif")
    assert man["grid"]["kind"] == "dem" and man["seed"] == 2
    assert sum(man["end_reasons"].values()) == 200


def test_cli_run_writes_every_file(run, case):
    rc, out = run
    assert rc == 0
    for name in EXPECTED_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name


def test_manifest_hashes_and_settings(run, case):
    _, out = run
    man = json.loads((out / "manifest.json").read_text())
    assert set(man["inputs"]) == {"scenario", "terrain", "zones_polygons"}
    for role, fname in (("scenario", "scenario.toml"), ("terrain", "dem.tif"), ("zones_polygons", "zones.geojson")):
        assert man["inputs"][role]["sha256"] == _sha(case / fname)
    assert man["seed"] == 7 and man["n_boulders"] == 200 and sum(man["end_reasons"].values()) == 200
    assert man["rockpipe_version"] and man["settings"]["bounce_law"] == "MatrixBounceLaw"
    for name, digest in man["files"].items():
        assert _sha(out / name) == digest


def test_stop_points_geojson_and_csv(run):
    _, out = run
    doc = json.loads((out / "stops.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 200
    f = doc["features"][0]
    assert f["geometry"]["type"] == "Point" and len(f["geometry"]["coordinates"]) == 3
    assert doc["crs"]["properties"]["name"] == "EPSG:2056"
    import pandas as pd
    st = pd.read_csv(out / "stops.csv")
    assert len(st) == 200 and set(st.reason) <= {"stopped", "left_terrain", "step_limit", "hole"}


def test_vtk_trajectories_readable(run):
    _, out = run
    m = meshio.read(out / "trajectories.vtu")
    assert [c.type for c in m.cells] == ["line"]
    b = m.point_data["boulder"]
    assert len(m.points) > 100 and set(np.unique(b)) <= set(range(10)) and len(np.unique(b)) >= 5
    seg = m.cells[0].data
    assert np.all(b[seg[:, 0]] == b[seg[:, 1]])                 # no segment joins two boulders
    assert np.isfinite(m.points).all()


def test_lines_and_contour(run):
    _, out = run
    import pandas as pd
    ln = pd.read_csv(out / "lines.csv")
    assert len(ln) > 0 and set(ln.line) == {"road"} and (ln.Ec_max > 0).all()
    cont = json.loads((out / "contour.geojson").read_text())["features"][0]
    assert cont["properties"]["pass_frequency"] == 0.01
    coords = np.concatenate([np.asarray(c) for c in cont["geometry"]["coordinates"]])
    assert coords[:, 0].min() >= X0 - H and coords[:, 0].max() <= X0 + NX * H + H


# -- scenario validation -----------------------------------------------------
@pytest.mark.parametrize("old, new, key", [
    ("fall_height = 5.0", "fal_height = 5.0", "release.fal_height"),
    ("fall_height = 5.0", "fall_height = -1.0", "release.fall_height"),
    ('law = "matrix"', 'law = "magic"', "bounce.law"),
    ("n_boulders = 300", "n_boulders = 0", "simulation.n_boulders"),
    ("R_m = 0.3", "R_m = -0.3", "zones.soils.1.R_m"),
    ('path = "dem.tif"', 'path = "nope.tif"', "terrain.path"),
    ("rb_rm = 0.5\nM_a = [0.70, 0.02, -0.05, 0.02, -0.35, 0.01, 0.15, 0.02, 0.30]", "rb_rm = 0.5\nM_a = [0.7]",
     "bounce.nodes[0].M_a"),
    ('distribution = "normal"', 'distribution = "weibull"', "release.volume.distribution"),
    ("[outputs]", "[outputz]", "outputz"),
    ("trajectories = 10", "trajectories = -1", "outputs.trajectories"),
])
def test_bad_scenario_keys_name_the_key(case, tmp_path, old, new, key):
    text = (case / "scenario.toml").read_text()
    assert old in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new, 1).replace('"dem.tif"', f'"{case / "dem.tif"}"').replace(
        '"zones.geojson"', f'"{case / "zones.geojson"}"'))
    with pytest.raises(InputError) as exc:
        load_scenario(bad)
    assert exc.value.parameter == key
    assert key in str(exc.value)


def test_classical_law_scenario(case, tmp_path):
    text = (case / "scenario.toml").read_text()
    head, tail = text.split("[bounce]")
    tail = tail[tail.index("[simulation]"):]
    text = head + '[bounce]\nlaw = "classical"\nR_n = { mean = 0.3, sd = 0.05 }\nR_t = { mean = 0.8, sd = 0.05 }\n' \
        + tail
    (case / "classical.toml").write_text(text)
    sc = load_scenario(case / "classical.toml", overrides={"n_boulders": 50})
    surf, zones, release, law, lines = sc.load()
    assert type(law).__name__ == "ClassicalBounceLaw" and law.rn_mean == 0.3 and sc.n_boulders == 50
    assert lines[0][0] == "road" and zones.ids.tolist() == [1, 2]


def test_cli_bad_override_names_the_option(case, tmp_path):
    with pytest.raises(InputError) as exc:
        _cli(["trajectory", "run", str(case / "scenario.toml"), "--out", str(tmp_path / "o"), "--boulders", "0"])
    assert exc.value.parameter == "--boulders"
