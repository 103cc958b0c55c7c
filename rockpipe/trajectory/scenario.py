"""Scenario files (TOML) of a trajectory run: :func:`load_scenario` -> :class:`Scenario`.

The schema is documented in docs/trajectory.md ("Scenario file"). Every
error is an :class:`~rockpipe.errors.InputError` naming the dotted key
(``release.fall_height``, ``bounce.nodes[1].M_a``...) and the allowed
range; unknown keys are errors. Relative paths are taken from the folder
of the scenario file.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rockpipe.checks import check_each, check_range
from rockpipe.errors import InputError

from .bounce import BounceLaw, ClassicalBounceLaw, MatrixBounceLaw
from .zones import Release

SECTIONS = ("terrain", "zones", "release", "bounce", "simulation", "lines", "outputs", "extensions")
TERRAIN_KEYS = ("path", "crs", "bucket_size")
ZONES_KEYS = ("raster", "polygons", "id_property", "default", "soils")
RELEASE_KEYS = ("points", "polygons", "volume", "density", "velocity", "velocity_sd", "fall_height", "volume_min")
VOLUME_KEYS = ("distribution", "value", "mean", "sd", "min", "max")
BOUNCE_KEYS = ("law", "R_n", "R_t", "rolling_spin", "nodes", "library")
NODE_KEYS = ("grain_shape", "rb_rm", "M_a", "Sigma_a", "Sigma_a_sd")
DIST_KEYS = ("mean", "sd")
SIM_KEYS = ("n_boulders", "seed", "use_posterior_mean", "deviation", "clamp_deviation", "vn_min", "stop_energy",
            "stop_speed", "max_impacts", "max_steps", "rolling", "vn_roll", "mu_roll", "vn_hop", "record_impacts", "workers",
            "energy_cap")
LINE_KEYS = ("name", "points")
OUTPUT_KEYS = ("trajectories", "contour_level", "percentiles", "histogram_bins", "png")
#: Keys of a [terrain] / ... table that hold file paths (hashed in the manifest).


@dataclass
class Scenario:
    """A validated scenario (see docs/trajectory.md)."""

    terrain_path: Path
    terrain_crs: object = None
    bucket_size: float | None = None
    zones_raster: Path | None = None
    zones_polygons: Path | None = None
    zones_id_property: str = "zone"
    zones_default: int | None = None
    soils: dict = field(default_factory=dict)
    release: Release = field(default_factory=Release)
    release_polygons_path: Path | None = None
    bounce: dict = field(default_factory=dict)
    n_boulders: int = 1000
    seed: int = 0
    simulate_kwargs: dict = field(default_factory=dict)
    lines: list = field(default_factory=list)               # [(name, ndarray (m, 2))]
    lines_path: Path | None = None
    outputs: dict = field(default_factory=dict)
    source_path: Path | None = None
    source: dict = field(default_factory=dict)

    def input_files(self) -> dict:
        """``{role: path}`` of every input file (scenario, terrain, zones, release, lines)."""
        out = {}
        if self.source_path is not None:
            out["scenario"] = self.source_path
        out["terrain"] = self.terrain_path
        for role, p in (("zones_raster", self.zones_raster), ("zones_polygons", self.zones_polygons),
                        ("release_polygons", self.release_polygons_path), ("lines", self.lines_path)):
            if p is not None:
                out[role] = p
        if self.terrain_path.suffix.lower() == ".asc" and self.terrain_path.with_suffix(".prj").is_file():
            out["terrain_prj"] = self.terrain_path.with_suffix(".prj")
        return out

    def load(self):
        """Read the files: ``(terrain TriSurface, Zones, Release, BounceLaw, lines [(name, array)])``."""
        from .io import read_raster, read_terrain, terrain_grid, zones_from_geojson
        from .zones import Zones
        surf = read_terrain(self.terrain_path, crs=self.terrain_crs, bucket_size=self.bucket_size)
        if self.zones_polygons is not None:
            zones = zones_from_geojson(self.zones_polygons, terrain_grid(surf), self.soils,
                                       id_property=self.zones_id_property, default=self.zones_default,
                                       crs=surf.crs)
        elif self.zones_raster is not None:
            zr = read_raster(self.zones_raster, name="zones.raster")
            if not self.soils:
                raise InputError("zones.soils", {}, "a soil table for the zone ids of zones.raster")
            zones = Zones(zr, self.soils, default=self.zones_default)
        else:
            if not self.soils:
                raise InputError("zones.soils", {}, "at least one zone (e.g. [zones.soils.1] R_m = 0.3)")
            zones = Zones(None, self.soils, default=self.zones_default)
        law = build_bounce_law(self.bounce)
        return surf, zones, self.release, law, self.lines


def load_library_law(path) -> BounceLaw:
    """``rockpipe.bouncing.library.PosteriorLibrary.load(path).to_bounce_law()`` (clear error if unavailable)."""
    try:
        from rockpipe.bouncing.library import PosteriorLibrary
    except ImportError as exc:
        raise InputError("bounce.law", "library", "'matrix' or 'classical' for now: the posterior library "
                         f"(rockpipe.bouncing.library.PosteriorLibrary) is not available ({exc})") from None
    try:
        return PosteriorLibrary.load(path).to_bounce_law()
    except InputError:
        raise
    except Exception as exc:  # the library's own failure: report it against the scenario key
        raise InputError("bounce.library", str(path), f"a posterior library PosteriorLibrary.load can read "
                                                      f"({type(exc).__name__}: {exc})") from None


def build_bounce_law(spec: dict) -> BounceLaw:
    """A bounce law from a validated ``[bounce]`` description (see :func:`_bounce`)."""
    if spec["law"] == "library":
        return load_library_law(spec["library"])
    if spec["law"] == "classical":
        return ClassicalBounceLaw(spec["R_n"]["mean"], spec["R_n"]["sd"], spec["R_t"]["mean"], spec["R_t"]["sd"],
                                  rolling_spin=spec["rolling_spin"])
    nodes = {(n["grain_shape"], n["rb_rm"]): (np.asarray(n["M_a"], float), np.asarray(n["Sigma_a"], float))
             for n in spec["nodes"]}
    return MatrixBounceLaw(nodes)


def load_scenario(source: str | Path, *, text: bool = False, overrides: dict | None = None) -> Scenario:
    """Read and validate a scenario TOML file (or a TOML string with ``text=True``).

    ``overrides`` (``{"n_boulders": N, "seed": S}``) replace the
    ``[simulation]`` values (the command line's ``--boulders`` / ``--seed``).
    """
    if text:
        raw, base, path = str(source), Path.cwd(), None
    else:
        path = Path(source)
        if not path.is_file():
            raise InputError("scenario", str(path), "an existing TOML file")
        raw, base, path = path.read_text(), path.resolve().parent, path.resolve()
    try:
        data = tomllib.loads(raw)
    except tomllib.TOMLDecodeError as exc:
        raise InputError("scenario", str(source) if not text else "<text>", f"valid TOML ({exc})") from None
    sc = scenario_from_dict(data, base, overrides)
    sc.source_path = path
    return sc


# -- validation helpers ----------------------------------------------------
def _no_unknown(table: dict, known, prefix: str) -> None:
    for key in table:
        if key not in known:
            raise InputError(f"{prefix}{key}", table[key], f"a known key ({', '.join(known)})")


def _table(data: dict, key: str, dotted: str, required: bool = False) -> dict:
    if key not in data:
        if required:
            raise InputError(dotted, None, "a table")
        return {}
    if not isinstance(data[key], dict):
        raise InputError(dotted, data[key], "a table")
    return data[key]


def _isnum(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _num(t: dict, key: str, dotted: str, default, lo: float, hi: float, lo_open=False, hi_open=False,
         unit: str = ""):
    """``t[key]`` (or ``default``; None stays None: an unset optional key) as a float in the range."""
    v = t.get(key, default)
    if v is None:
        return None
    return float(check_range(dotted, v, lo, hi, low_open=lo_open, high_open=hi_open, unit=unit))


def _int(t: dict, key: str, dotted: str, default, lo: int, hi: float = math.inf):
    """``t[key]`` (or ``default``) as an integer in [lo, hi]."""
    return check_range(dotted, t.get(key, default), lo, hi, integer=True)


def _bool(t: dict, key: str, dotted: str, default: bool) -> bool:
    v = t.get(key, default)
    if not isinstance(v, bool):
        raise InputError(dotted, v, "true or false")
    return v


def _path(v, dotted: str, base: Path, suffixes=None) -> Path:
    if not isinstance(v, str) or not v:
        raise InputError(dotted, v, "a file path (string)")
    p = Path(v)
    p = p if p.is_absolute() else (base / p)
    if not p.is_file():
        raise InputError(dotted, v, f"an existing file (looked for {p})")
    if suffixes and p.suffix.lower() not in suffixes:
        raise InputError(dotted, v, f"a file with suffix in {tuple(suffixes)}")
    return p.resolve()


def _points(v, dotted: str, min_points: int = 1) -> np.ndarray:
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        raise InputError(dotted, v, "a list of [x, y] pairs") from None
    if a.ndim != 2 or a.shape[1] != 2 or len(a) < min_points or not np.isfinite(a).all():
        raise InputError(dotted, v, f"a list of at least {min_points} [x, y] pairs of finite numbers")
    return a


def scenario_from_dict(data: dict, base: Path | None = None, overrides: dict | None = None) -> Scenario:
    """Validate a parsed scenario document (paths relative to ``base``)."""
    from .io import MESH_SUFFIXES, RASTER_SUFFIXES, soil_from_mapping
    base = Path.cwd() if base is None else Path(base)
    _no_unknown(data, SECTIONS, "")

    ter = _table(data, "terrain", "terrain", required=True)
    _no_unknown(ter, TERRAIN_KEYS, "terrain.")
    if "path" not in ter:
        raise InputError("terrain.path", None, "the terrain file (.asc, .tif, .stl, .obj, .vtu, ...)")
    tpath = _path(ter["path"], "terrain.path", base, RASTER_SUFFIXES + MESH_SUFFIXES)
    crs = ter.get("crs")
    if crs is not None:
        if not isinstance(crs, str):
            raise InputError("terrain.crs", crs, "a CRS string such as 'EPSG:2056'")
        from .io import _crs
        try:
            _crs(crs)
        except InputError as exc:
            raise InputError("terrain.crs", crs, exc.allowed) from None
    bucket = _num(ter, "bucket_size", "terrain.bucket_size", None, 0, 10_000, lo_open=True, unit="m")

    zon = _table(data, "zones", "zones")
    _no_unknown(zon, ZONES_KEYS, "zones.")
    zr = _path(zon["raster"], "zones.raster", base, RASTER_SUFFIXES) if "raster" in zon else None
    zp = _path(zon["polygons"], "zones.polygons", base, (".geojson", ".json")) if "polygons" in zon else None
    if zr is not None and zp is not None:
        raise InputError("zones", "raster and polygons", "either zones.raster or zones.polygons, not both")
    idp = zon.get("id_property", "zone")
    if not isinstance(idp, str):
        raise InputError("zones.id_property", idp, "a property name (string)")
    zdef = None
    if "default" in zon:
        zdef = _int(zon, "default", "zones.default", None, -2 ** 31)
    soils = {}
    st = _table(zon, "soils", "zones.soils")
    for key, val in st.items():
        try:
            zid = int(key)
        except ValueError:
            raise InputError(f"zones.soils.{key}", key, "an integer zone id as the table name") from None
        if not isinstance(val, dict):
            raise InputError(f"zones.soils.{key}", val, "a table with R_m, grain_shape, ...")
        soils[zid] = soil_from_mapping(val, f"zones.soils.{key}")
    if zdef is not None and soils and zp is None and zdef not in soils:
        raise InputError("zones.default", zdef, f"one of the zone ids {sorted(soils)}")

    rel_t = _table(data, "release", "release", required=True)
    _no_unknown(rel_t, RELEASE_KEYS, "release.")
    points = polygons = rpp = None
    if "points" in rel_t and "polygons" in rel_t:
        raise InputError("release", "points and polygons", "either release.points or release.polygons")
    if "points" in rel_t:
        points = _points(rel_t["points"], "release.points")
    elif "polygons" in rel_t:
        pv = rel_t["polygons"]
        if isinstance(pv, str):
            from .io import read_geojson_polygons
            rpp = _path(pv, "release.polygons", base, (".geojson", ".json"))
            polygons = read_geojson_polygons(rpp, "release.polygons")
        elif isinstance(pv, list) and pv:
            polygons = [_points(p, f"release.polygons[{k}]", 3) for k, p in enumerate(pv)]
        else:
            raise InputError("release.polygons", pv, "a GeoJSON path or a list of polygons [[x, y], ...]")
    else:
        raise InputError("release.points", None, "release.points (list of [x, y]) or release.polygons")
    volume = _volume(rel_t.get("volume", {"distribution": "fixed", "value": 1.0}))
    release = Release(points=points, polygons=polygons, volume=volume,
                      density=_num(rel_t, "density", "release.density", 2650.0, 100, 20000, unit="kg/m^3"),
                      velocity=tuple(float(c) for c in check_each("release.velocity",
                                                                   rel_t.get("velocity", [0.0, 0.0, 0.0]),
                                                                   -200, 200, length=3, unit="m/s")),
                      velocity_sd=_num(rel_t, "velocity_sd", "release.velocity_sd", 0.0, 0, 100, unit="m/s"),
                      fall_height=_num(rel_t, "fall_height", "release.fall_height", 0.0, 0, 1000, unit="m"),
                      volume_min=_num(rel_t, "volume_min", "release.volume_min", 1e-3, 0, 10_000, lo_open=True,
                                      unit="m^3"))

    bounce = _bounce(_table(data, "bounce", "bounce", required=True), base)

    sim = _table(data, "simulation", "simulation")
    _no_unknown(sim, SIM_KEYS, "simulation.")
    sim = dict(sim)
    for k, v in (overrides or {}).items():
        if v is not None:
            sim[k] = v
    n = _int(sim, "n_boulders", "simulation.n_boulders", 1000, 1, 10_000_000)
    seed = _int(sim, "seed", "simulation.seed", 0, 0, 2 ** 63 - 1)
    kw = {}
    for key, lo, hi, lo_open, unit in (("vn_min", 0, 100, True, "m/s"), ("stop_speed", 0, 100, False, "m/s"),
                                       ("vn_roll", 0, 100, False, "m/s"), ("mu_roll", 0, 10, False, ""),
                                       ("vn_hop", 0, 100, True, "m/s")):
        if key in sim:
            kw[key] = _num(sim, key, f"simulation.{key}", None, lo, hi, lo_open=lo_open, unit=unit)
    if "stop_energy" in sim:
        kw["stop_energy"] = _num(sim, "stop_energy", "simulation.stop_energy", None, 0, 10 ** 12, unit="J")
    if "record_impacts" in sim:
        kw["record_impacts"] = _int(sim, "record_impacts", "simulation.record_impacts", None, 0)
    if "workers" in sim:
        kw["workers"] = _int(sim, "workers", "simulation.workers", None, 1, 1024)
    for key in ("max_impacts", "max_steps"):
        if key in sim:
            kw[key] = _int(sim, key, f"simulation.{key}", None, 1)
    for key in ("use_posterior_mean", "deviation", "clamp_deviation", "energy_cap"):
        if key in sim:
            kw[key] = _bool(sim, key, f"simulation.{key}", False)
    if "rolling" in sim:
        if sim["rolling"] not in ("friction", "law"):
            raise InputError("simulation.rolling", sim["rolling"], "'friction' or 'law'")
        kw["rolling"] = sim["rolling"]

    lines, lines_path = [], None
    if "lines" in data:
        lv = data["lines"]
        if isinstance(lv, str):
            from .io import read_geojson_lines
            lines_path = _path(lv, "lines", base, (".geojson", ".json"))
            lines = read_geojson_lines(lines_path, "lines")
        elif isinstance(lv, list):
            for k, item in enumerate(lv):
                if not isinstance(item, dict):
                    raise InputError(f"lines[{k}]", item, "a table with name and points")
                _no_unknown(item, LINE_KEYS, f"lines[{k}].")
                if "points" not in item:
                    raise InputError(f"lines[{k}].points", None, "a polyline [[x, y], [x, y], ...]")
                name = item.get("name", f"line{k}")
                if not isinstance(name, str) or not name:
                    raise InputError(f"lines[{k}].name", name, "a non-empty string")
                lines.append((name, _points(item["points"], f"lines[{k}].points", 2)))
        else:
            raise InputError("lines", lv, "a GeoJSON path or an array of tables [[lines]]")
        names = [nm for nm, _ in lines]
        if len(set(names)) != len(names):
            raise InputError("lines", names, "distinct line names")

    out = _table(data, "outputs", "outputs")
    _no_unknown(out, OUTPUT_KEYS, "outputs.")
    outputs = dict(trajectories=_int(out, "trajectories", "outputs.trajectories", 100, 0, 100_000),
                   contour_level=_num(out, "contour_level", "outputs.contour_level", 0.01, 0, 1, lo_open=True,
                                      hi_open=True),
                   histogram_bins=_int(out, "histogram_bins", "outputs.histogram_bins", 30, 1, 10_000),
                   png=_bool(out, "png", "outputs.png", True))
    pct = check_each("outputs.percentiles", out.get("percentiles", [50, 95, 99]), 0, 100, low_open=True,
                     high_open=True)
    outputs["percentiles"] = [float(q) for q in pct]
    kw["record_paths"] = max(outputs["trajectories"], 0)
    if "extensions" in data:
        from .extensions import from_mapping
        ext = from_mapping(data["extensions"], "extensions")
        zids = set(soils)
        for k, zd in enumerate(ext.zone_dissipation):
            if zids and zp is None and zd.zone not in zids:
                raise InputError(f"extensions.zone_dissipation[{k}].zone", zd.zone, f"one of the zone ids {sorted(zids)}")
        kw["extensions"] = ext

    return Scenario(terrain_path=tpath, terrain_crs=crs, bucket_size=bucket, zones_raster=zr, zones_polygons=zp,
                    zones_id_property=idp, zones_default=zdef, soils=soils, release=release,
                    release_polygons_path=rpp, bounce=bounce, n_boulders=n, seed=seed, simulate_kwargs=kw,
                    lines=lines, lines_path=lines_path, outputs=outputs, source=data)


def _volume(v) -> tuple:
    if _isnum(v):
        check_range("release.volume", v, 0, low_open=True, unit="m^3", note="or a table {distribution = ...}")
        return ("fixed", float(v))
    if not isinstance(v, dict):
        raise InputError("release.volume", v, "a number [m^3] or a table {distribution = ...}")
    _no_unknown(v, VOLUME_KEYS, "release.volume.")
    kind = v.get("distribution", "fixed")
    need = {"fixed": ("value",), "normal": ("mean", "sd"), "lognormal": ("mean", "sd"), "uniform": ("min", "max")}
    if kind not in need:
        raise InputError("release.volume.distribution", kind, f"one of {tuple(need)}")
    vals = []
    for key in need[kind]:
        if key not in v:
            raise InputError(f"release.volume.{key}", None, f"a number (required by distribution '{kind}')")
        lo_open = key != "sd"
        vals.append(_num(v, key, f"release.volume.{key}", None, 0, 100_000, lo_open=lo_open, unit="m^3"))
    if kind == "uniform":
        check_range("release.volume.max", vals[1], vals[0], 100_000, low_open=True, unit="m^3",
                    note="above release.volume.min")
    return (kind, *vals)


def _dist(t, dotted: str, default) -> dict:
    v = t.get(dotted.split(".")[-1], default)
    if _isnum(v):
        v = {"mean": v, "sd": 0.0}
    if not isinstance(v, dict):
        raise InputError(dotted, v, "a table {mean = .., sd = ..} or a number")
    _no_unknown(v, DIST_KEYS, f"{dotted}.")
    return {"mean": _num(v, "mean", f"{dotted}.mean", default["mean"], 0, 1),
            "sd": _num(v, "sd", f"{dotted}.sd", default["sd"], 0, 1)}


def _bounce(t: dict, base: Path | None = None) -> dict:
    _no_unknown(t, BOUNCE_KEYS, "bounce.")
    law = t.get("law")
    if law not in ("classical", "matrix", "library"):
        raise InputError("bounce.law", law, "'classical', 'matrix' or 'library'")
    if law == "library":
        for key in ("R_n", "R_t", "rolling_spin", "nodes"):
            if key in t:
                raise InputError(f"bounce.{key}", "...", "not used with law = 'library' (give bounce.library)")
        lib = t.get("library")
        if not isinstance(lib, str) or not lib:
            raise InputError("bounce.library", lib, "the path of a posterior library (law = 'library')")
        p = Path(lib)
        p = p if p.is_absolute() else (Path.cwd() if base is None else Path(base)) / p
        if not p.exists():
            raise InputError("bounce.library", lib, f"an existing posterior library (looked for {p})")
        return {"law": law, "library": str(p.resolve())}
    if "library" in t:
        raise InputError("bounce.library", t["library"], "only with law = 'library'")
    if law == "classical":
        if "nodes" in t:
            raise InputError("bounce.nodes", "...", "no nodes with law = 'classical' (use R_n, R_t)")
        return {"law": law, "R_n": _dist(t, "bounce.R_n", {"mean": 0.35, "sd": 0.05}),
                "R_t": _dist(t, "bounce.R_t", {"mean": 0.8, "sd": 0.05}),
                "rolling_spin": _bool(t, "rolling_spin", "bounce.rolling_spin", False)}
    for key in ("R_n", "R_t", "rolling_spin"):
        if key in t:
            raise InputError(f"bounce.{key}", t[key], "not used with law = 'matrix' (give bounce.nodes)")
    nodes = t.get("nodes")
    if not isinstance(nodes, list) or not nodes:
        raise InputError("bounce.nodes", nodes, "at least one [[bounce.nodes]] table (grain_shape, rb_rm, M_a, "
                                                "Sigma_a or Sigma_a_sd)")
    out, seen = [], set()
    for k, node in enumerate(nodes):
        p = f"bounce.nodes[{k}]"
        if not isinstance(node, dict):
            raise InputError(p, node, "a table")
        _no_unknown(node, NODE_KEYS, f"{p}.")
        shape = node.get("grain_shape", "disc")
        if not isinstance(shape, str) or not shape:
            raise InputError(f"{p}.grain_shape", shape, "a grain-shape name")
        rb = _num(node, "rb_rm", f"{p}.rb_rm", None, 0, 1000, lo_open=True)
        if rb is None:
            raise InputError(f"{p}.rb_rm", None, "a number R_b/R_m in (0, 1000]")
        if (shape, rb) in seen:
            raise InputError(f"{p}.rb_rm", rb, f"distinct (grain_shape, rb_rm) nodes; ({shape}, {rb}) repeats")
        seen.add((shape, rb))
        if "M_a" not in node:
            raise InputError(f"{p}.M_a", None, "9 numbers a_xx a_xy a_xw a_yx a_yy a_yw a_wx a_wy a_ww")
        M = np.array(check_each(f"{p}.M_a", node["M_a"], -10, 10, length=9), float)
        if ("Sigma_a" in node) == ("Sigma_a_sd" in node):
            raise InputError(f"{p}.Sigma_a", None, "exactly one of Sigma_a (9 x 9) or Sigma_a_sd (9 sds)")
        if "Sigma_a_sd" in node:
            sd = np.array(check_each(f"{p}.Sigma_a_sd", node["Sigma_a_sd"], 0, 10, length=9,
                                     note="standard deviations"), float)
            S = np.diag(sd ** 2)
        else:
            try:
                S = np.asarray(node["Sigma_a"], float)
            except (TypeError, ValueError):
                raise InputError(f"{p}.Sigma_a", node["Sigma_a"], "a 9 x 9 matrix") from None
            if S.shape != (9, 9) or not np.isfinite(S).all():
                raise InputError(f"{p}.Sigma_a", node["Sigma_a"], "a 9 x 9 matrix of finite numbers")
            if not np.allclose(S, S.T, atol=1e-12):
                raise InputError(f"{p}.Sigma_a", "not symmetric", "a symmetric 9 x 9 covariance matrix")
            if np.linalg.eigvalsh(S).min() < -1e-10:
                raise InputError(f"{p}.Sigma_a", "not positive semi-definite",
                                 "a positive semi-definite 9 x 9 covariance matrix")
        out.append({"grain_shape": shape, "rb_rm": rb, "M_a": M.tolist(), "Sigma_a": S.tolist()})
    return {"law": law, "nodes": out}
