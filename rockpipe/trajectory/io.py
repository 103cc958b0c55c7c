"""Terrain, zone and line files: GeoTIFF (rasterio), meshes (meshio), GeoJSON polygons and polylines.

* :func:`read_raster` -- ESRI ASCII grid or GeoTIFF as a :class:`~.grid.Raster`
  (south to north, NODATA -> NaN, CRS kept).
* :func:`write_geotiff` -- a raster as a single-band float32 GeoTIFF with the
  grid's north-up transform and CRS (NaN = nodata).
* :func:`read_terrain` -- a DEM raster or a mesh as a :class:`~.terrain.TriSurface`.
* :func:`zones_from_geojson` -- soil polygons rasterised onto a grid
  (point-in-polygon at cell centres with :class:`matplotlib.path.Path`).
* :func:`read_geojson_polygons`, :func:`read_geojson_lines` -- geometries as
  numpy arrays (release areas, evaluation lines).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rockpipe.checks import check_range
from rockpipe.errors import InputError

from .grid import GridSpec, Raster
from .terrain import MESH_SUFFIXES, TriSurface, read_mesh, surface_from_dem
from .zones import SoilParams, Zones

RASTER_SUFFIXES = (".asc", ".tif", ".tiff")


def _crs(value):
    """A rasterio CRS from a CRS, a string ('EPSG:2056', WKT, PROJ) or None."""
    if value is None or value == "":
        return None
    from rasterio.crs import CRS
    if isinstance(value, CRS):
        return value
    try:
        return CRS.from_user_input(value)
    except Exception as exc:
        raise InputError("crs", value, f"a CRS rasterio understands ({exc})") from None


def grid_transform(spec: GridSpec):
    """North-up affine transform of a grid (top-left corner, negative row step)."""
    from affine import Affine
    return Affine(spec.dx, 0.0, spec.x0, 0.0, -spec.dy, spec.y0 + spec.nrows * spec.dy)


def read_raster(path: str | Path, crs=None, name: str = "raster") -> Raster:
    """Read an ESRI ASCII grid (``.asc``) or a GeoTIFF (``.tif``/``.tiff``) with rasterio (GDAL).

    The one raster reader of the package (ESRI ASCII headers with ``xllcorner`` or ``xllcenter``,
    ``cellsize`` or ``dx``/``dy``, ``NODATA_value``; a ``.prj`` beside an ``.asc`` gives its CRS).

    Parameters
    ----------
    path : str or Path
        File to read (band 1).
    crs : object, optional
        CRS to attach when the file has none.
    name : str
        Parameter name used in error messages.

    Returns
    -------
    Raster
        Data south to north, NODATA (and masked cells) -> NaN, ``crs`` set.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(name, str(path), "an existing .asc, .tif or .tiff file")
    suf = path.suffix.lower()
    if suf not in RASTER_SUFFIXES:
        raise InputError(name, str(path), f"a raster with suffix in {RASTER_SUFFIXES}")
    import rasterio
    try:
        with rasterio.open(path) as ds:
            t = ds.transform
            if t.b != 0 or t.d != 0:
                raise InputError(f"{name} transform", tuple(t)[:6], "a north-up grid without rotation")
            band = ds.read(1, masked=True).astype(float)
            data = band.filled(np.nan)
            if ds.nodata is not None and np.isfinite(ds.nodata):
                data[data == ds.nodata] = np.nan
            dx, dy = float(t.a), float(t.e)
            x0 = float(t.c)
            if dy < 0:                                     # usual north-up: row 0 is north
                data = data[::-1]
                dy = -dy
                y0 = float(t.f) - ds.height * dy
            else:
                y0 = float(t.f)
            if dx <= 0:
                raise InputError(f"{name} transform", tuple(t)[:6], "a positive x cell size")
            file_crs = ds.crs
    except rasterio.errors.RasterioIOError as exc:
        raise InputError(name, str(path), f"a raster rasterio can read ({exc})") from None
    spec = GridSpec(x0, y0, dx, dy, data.shape[1], data.shape[0])
    return Raster(np.ascontiguousarray(data), spec, crs=file_crs if file_crs is not None else _crs(crs))


def read_esri_ascii(path: str | Path, crs=None) -> Raster:
    """Read an ESRI ASCII grid: :func:`read_raster` (kept as a name for existing callers)."""
    if Path(path).suffix.lower() != ".asc":
        raise InputError("path", str(path), "an ESRI ASCII grid (.asc)")
    return read_raster(path, crs=crs, name="path")


def write_geotiff(path: str | Path, raster: Raster, crs=None, dtype: str = "float32") -> Path:
    """Write ``raster`` as a single-band GeoTIFF (north-up, NaN -> nodata NaN; integers: nodata none).

    Parameters
    ----------
    path : str or Path
        Output file.
    raster : Raster
        Data south to north and geometry [m].
    crs : object, optional
        Overrides ``raster.crs``.
    dtype : str
        ``"float32"`` (default), ``"float64"`` or an integer type.
    """
    import rasterio
    s = raster.spec
    crs = _crs(crs if crs is not None else raster.crs)
    floating = np.dtype(dtype).kind == "f"
    profile = dict(driver="GTiff", height=s.nrows, width=s.ncols, count=1, dtype=dtype,
                   transform=grid_transform(s), crs=crs, compress="deflate")
    if floating:
        profile["nodata"] = np.nan
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(np.asarray(raster.data)[::-1].astype(dtype), 1)
    return Path(path)


def read_terrain(path: str | Path, crs=None, bucket_size: float | None = None) -> TriSurface:
    """Read a terrain: a DEM (``.asc``, ``.tif``, ``.tiff``) or a mesh (``.stl``, ``.obj``, ``.vtu``, ...).

    A DEM is triangulated by :func:`~.terrain.surface_from_dem` with the
    DEM's own grid as the statistics grid; its CRS is kept (``crs`` is
    used when the file has none). A mesh is read with meshio
    (:func:`~.terrain.read_mesh`).
    """
    path = Path(path)
    suf = path.suffix.lower()
    if suf in RASTER_SUFFIXES:
        dem = read_raster(path, crs=crs, name="terrain.path")
        if not np.isfinite(dem.data).any():
            raise InputError("terrain.path", str(path), "a DEM with at least one valid elevation")
        return surface_from_dem(dem)
    if suf in MESH_SUFFIXES:
        return read_mesh(path, bucket_size=bucket_size, crs=_crs(crs))
    raise InputError("terrain.path", str(path), f"a file with suffix in {RASTER_SUFFIXES + MESH_SUFFIXES}")


def terrain_grid(surf: TriSurface) -> GridSpec:
    """Grid on which zones are rasterised: the DEM grid, else the bucket grid of a mesh."""
    return surf.dem_spec if surf.dem_spec is not None else surf.buckets


# -- GeoJSON ---------------------------------------------------------------
def _load_geojson(path, name):
    path = Path(path)
    if not path.is_file():
        raise InputError(name, str(path), "an existing GeoJSON file")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(name, str(path), f"valid JSON ({exc})") from None
    if doc.get("type") == "FeatureCollection":
        feats = doc.get("features", [])
    elif doc.get("type") == "Feature":
        feats = [doc]
    elif "coordinates" in doc:
        feats = [{"type": "Feature", "geometry": doc, "properties": {}}]
    else:
        raise InputError(name, str(path), "a GeoJSON FeatureCollection, Feature or geometry")
    return feats


def _polygons_of(geom, name):
    """List of (exterior (m, 2), [holes]) of a Polygon or MultiPolygon geometry."""
    kind = (geom or {}).get("type")
    if kind == "Polygon":
        rings = [geom["coordinates"]]
    elif kind == "MultiPolygon":
        rings = geom["coordinates"]
    else:
        raise InputError(f"{name} geometry", kind, "Polygon or MultiPolygon")
    out = []
    for poly in rings:
        arrs = [np.asarray(r, float)[:, :2] for r in poly]
        if not arrs or len(arrs[0]) < 3:
            raise InputError(f"{name} polygon", poly, "an exterior ring of at least 3 points")
        out.append((arrs[0], arrs[1:]))
    return out


def read_geojson_polygons(path: str | Path, name: str = "polygons") -> list[np.ndarray]:
    """Exterior rings (m, 2) [m] of every Polygon / MultiPolygon part of a GeoJSON file (holes ignored)."""
    return [ext for f in _load_geojson(path, name) for ext, _ in _polygons_of(f.get("geometry"), name)]


def read_geojson_lines(path: str | Path, name: str = "lines") -> list[tuple[str, np.ndarray]]:
    """``(name, polyline (m, 2))`` of every LineString / MultiLineString part of a GeoJSON file."""
    out = []
    for k, f in enumerate(_load_geojson(path, name)):
        geom = f.get("geometry") or {}
        props = f.get("properties") or {}
        label = str(props.get("name", props.get("id", f"line{k}")))
        if geom.get("type") == "LineString":
            parts = [geom["coordinates"]]
        elif geom.get("type") == "MultiLineString":
            parts = geom["coordinates"]
        else:
            raise InputError(f"{name} geometry", geom.get("type"), "LineString or MultiLineString")
        for m, part in enumerate(parts):
            out.append((label if len(parts) == 1 else f"{label}.{m}", np.asarray(part, float)[:, :2]))
    return out


def rasterise_polygons(polygons, values, spec: GridSpec) -> np.ndarray:
    """Burn ``values[k]`` into the cells of ``spec`` whose centre lies in polygon ``k`` (later wins).

    Parameters
    ----------
    polygons : list of (exterior (m, 2), list of holes)
        Polygons [m]; a cell centre inside a hole is not inside.
    values : sequence of float
        Value per polygon.
    spec : GridSpec
        Target grid.

    Returns
    -------
    ndarray (nrows, ncols)
        Values south to north, NaN outside every polygon.
    """
    from matplotlib.path import Path as MPath
    xc, yc = spec.centres()
    X, Y = np.meshgrid(xc, yc)
    pts = np.column_stack([X.ravel(), Y.ravel()])
    out = np.full(len(pts), np.nan)
    for (ext, holes), val in zip(polygons, values):
        lo, hi = ext.min(0), ext.max(0)
        box = np.nonzero((pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1]))[0]
        if box.size == 0:
            continue
        inside = MPath(ext).contains_points(pts[box])
        for h in holes:
            inside &= ~MPath(h).contains_points(pts[box])
        out[box[inside]] = val
    return out.reshape(spec.nrows, spec.ncols)


SOIL_KEYS = ("R_m", "grain_shape")


def soil_from_mapping(d: dict, where: str) -> SoilParams:
    """:class:`SoilParams` from ``{"R_m": .., "grain_shape": .., other...}`` (other keys go to ``extra``)."""
    # a missing R_m reads as None, which the range check reports with the allowed range
    rm = check_range(f"{where}.R_m", d.get("R_m"), 0.0, 100.0, low_open=True, high_open=True, unit="m")
    shape = d.get("grain_shape", "disc")
    if not isinstance(shape, str) or not shape:
        raise InputError(f"{where}.grain_shape", shape, "a grain-shape name (e.g. 'disc', 'clump')")
    extra = {k: v for k, v in d.items() if k not in SOIL_KEYS}
    return SoilParams(float(rm), shape, extra)


def zones_from_geojson(path: str | Path, spec: GridSpec, soils: dict | None = None, *,
                       id_property: str = "zone", default: int | None = None, crs=None) -> Zones:
    """Soil zones from GeoJSON polygons rasterised onto ``spec``.

    Each feature's properties give its zone id (``id_property``, default
    ``"zone"``; else the feature's 1-based position) and, optionally, its
    soil: ``R_m`` [m], ``grain_shape`` and any other soil parameter (kept in
    :attr:`SoilParams.extra`). ``soils`` (``{id: SoilParams}``) completes
    or overrides the properties. Cells whose centre lies in no polygon get
    the default zone. Overlaps: the later feature wins.
    """
    feats = _load_geojson(path, "zones.polygons")
    polys, vals, table = [], [], dict(soils or {})
    for k, f in enumerate(feats):
        props = dict(f.get("properties") or {})
        zid = props.pop(id_property, k + 1)
        if isinstance(zid, bool) or not isinstance(zid, (int, float)) or int(zid) != zid:
            raise InputError(f"zones.polygons feature {k} property '{id_property}'", zid, "an integer zone id")
        zid = int(zid)
        if zid not in table and "R_m" in props:
            table[zid] = soil_from_mapping(props, f"zones.polygons feature {k}")
        for part in _polygons_of(f.get("geometry"), f"zones.polygons feature {k}"):
            polys.append(part)
            vals.append(zid)
    missing = sorted(set(vals) - set(table))
    if missing:
        raise InputError("zones.soils", missing, "a soil (R_m, grain_shape) for every zone id of the polygons")
    data = rasterise_polygons(polys, vals, spec)
    return Zones(Raster(data, spec, crs=crs), table, default=default)
