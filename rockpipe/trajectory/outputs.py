"""Run-folder outputs of a trajectory simulation: :func:`write_outputs`.

Files (see docs/trajectory.md, "Outputs"):

* ``manifest.json`` -- rockpipe version, seed, settings, SHA-256 of every
  input file, counts by end reason, grid, list of files with their SHA-256;
* ``rasters/*.tif`` -- per-cell pass count and frequency, maxima, mean and
  percentiles of kinetic energy [J] and passing height [m] (GeoTIFF on the
  statistics grid = the input DEM grid, same transform and CRS);
* ``lines.csv`` (one row per boulder crossing a line: H^max [m], Ec^max [J]),
  ``lines.geojson``, ``lines_summary.csv``, ``lines_histograms.png``;
* ``stops.csv`` and ``stops.geojson`` -- end point of every boulder;
* ``trajectories.vtu`` -- sampled trajectories as VTK polylines (ParaView);
* ``contour.geojson`` -- the pass-frequency contour (default 1 %);
* ``map_frequency.png``, ``map_energy.png`` -- maps.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import pandas as pd

from rockpipe.errors import InputError
from rockpipe.rundir import sha256_file as sha256

from .engine import REASONS, SimulationResult, cell_statistics
from .grid import Raster
from .terrain import TriSurface

#: Time step of the parabola samples written to the VTK trajectories [s].
VTK_DT = 0.05
MANIFEST = "manifest.json"


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    return str(obj)


def _crs_text(crs):
    if crs is None:
        return None
    try:
        return crs.to_string()
    except AttributeError:
        return str(crs)


def contour_lines(raster: Raster, level: float) -> list[np.ndarray]:
    """Polylines (m, 2) [m] of the ``level`` iso-line of ``raster`` (cell-centre values, NaN = 0).

    Uses contourpy, matplotlib's contouring engine; the grid is padded by
    one cell of zeros so that contours are closed at the grid edge.
    """
    import contourpy
    s = raster.spec
    z = np.nan_to_num(np.asarray(raster.data, float), nan=0.0)
    z = np.pad(z, 1, constant_values=0.0)
    xc = s.x0 + (np.arange(s.ncols + 2) - 0.5) * s.dx
    yc = s.y0 + (np.arange(s.nrows + 2) - 0.5) * s.dy
    gen = contourpy.contour_generator(xc, yc, z, line_type="Separate")
    return [np.asarray(seg, float) for seg in gen.lines(level) if len(seg) >= 2]


def _stats(a, prefix: str) -> dict:
    a = a[np.isfinite(a)]
    keys = ("mean", "p50", "p95", "p99", "max")
    if not a.size:
        return {f"{prefix}_{k}": None for k in keys}
    vals = [a.mean(), *np.percentile(a, [50, 95, 99]), a.max()]
    return {f"{prefix}_{k}": float(v) for k, v in zip(keys, vals)}


def _feature(geom: dict, props: dict) -> dict:
    return {"type": "Feature", "geometry": geom, "properties": _jsonable(props)}


def _write_geojson(path: Path, features: list, crs=None) -> None:
    doc = {"type": "FeatureCollection", "features": features}
    text = _crs_text(crs)
    if text:
        # GeoJSON (RFC 7946) assumes WGS 84; the projected CRS is named as the legacy 2008 'crs' member
        doc["crs"] = {"type": "name", "properties": {"name": text}}
    path.write_text(json.dumps(doc))


def _dense_paths(paths: pd.DataFrame, g: float, dt: float = VTK_DT):
    """Points and segments of the recorded trajectories, parabolas sampled every ``dt`` [s]."""
    pts, pdata, cells = [], [], []
    nxt = 0
    for b, df in paths.groupby("boulder", sort=True):
        a = df[["t", "x", "y", "z", "vx", "vy", "vz"]].to_numpy()
        kind = df["kind"].to_numpy()
        rows = [a[0]]
        for k in range(1, len(a)):
            t0, t1 = a[k - 1, 0], a[k, 0]
            # a rolling step (kind 3) runs along a facet to the next sample: drawn straight, not as a parabola
            if t1 - t0 > dt and kind[k - 1] != 3:
                ts = np.arange(dt, t1 - t0, dt)
                p0, v0 = a[k - 1, 1:4], a[k - 1, 4:7]
                p = p0 + v0 * ts[:, None]
                p[:, 2] -= 0.5 * g * ts ** 2
                v = np.tile(v0, (len(ts), 1))
                v[:, 2] -= g * ts
                rows.extend(np.column_stack([t0 + ts, p, v]))
            rows.append(a[k])
        r = np.array(rows)
        m = len(r)
        pts.append(r[:, 1:4])
        pdata.append(np.column_stack([np.full(m, b), r[:, 0], np.linalg.norm(r[:, 4:7], axis=1), r[:, 4:7]]))
        if m >= 2:
            cells.append(np.column_stack([np.arange(m - 1), np.arange(1, m)]) + nxt)
        nxt += m
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 6)), np.zeros((0, 2), np.int64)
    return np.concatenate(pts), np.concatenate(pdata), (np.concatenate(cells) if cells else
                                                        np.zeros((0, 2), np.int64))


def write_outputs(result: SimulationResult, folder: str | Path, terrain: TriSurface, *, lines=None,
                  inputs: dict | None = None, scenario: dict | None = None, crs=None, contour_level: float = 0.01,
                  percentiles=(50, 95, 99), trajectories: int = 100, histogram_bins: int = 30, png: bool = True,
                  timings: dict | None = None) -> dict:
    """Write the run folder of a simulation.

    Parameters
    ----------
    result : SimulationResult
        Output of :func:`~rockpipe.trajectory.engine.simulate` on ``terrain``.
    folder : str or Path
        Run folder (created).
    terrain : TriSurface
        The terrain simulated; its ``crs`` is written to the GeoTIFFs. For a
        DEM read with :func:`~rockpipe.trajectory.io.read_terrain` (or
        ``surface_from_dem(dem, cells="dem")``) the statistics grid is the
        DEM grid, so the GeoTIFFs have the input's transform and CRS.
    lines : list of array_like or of (name, array_like), optional
        The evaluation lines given to ``simulate`` (names default to ``line0``...).
    inputs : dict, optional
        ``{role: path}`` of the input files, hashed (SHA-256) into the manifest.
    scenario : dict, optional
        The scenario document, copied into the manifest.
    crs : object, optional
        Overrides ``terrain.crs``.
    contour_level : float
        Pass frequency of the contour [-] (0.01 = 1 %).
    percentiles : sequence of float
        Percentiles of the per-cell energy and height rasters.
    trajectories : int
        Number of recorded trajectories written to the VTK file (at most ``record_paths`` of the run).
    histogram_bins : int
        Bins of the evaluation-line histograms.
    png : bool
        Draw the PNG maps and histograms.
    timings : dict, optional
        Extra timings [s] to store in the manifest (e.g. ``{"simulate": 3.2}``).

    Returns
    -------
    dict
        The manifest.
    """
    t_start = time.perf_counter()
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    (out / "rasters").mkdir(exist_ok=True)
    from . import io as tio
    g = result.cell_grid
    if g != terrain.buckets:
        raise InputError("terrain", "a different grid", "the terrain the result was simulated on")
    crs = tio._crs(crs if crs is not None else terrain.crs)
    names = []
    polylines = []
    for k, ln in enumerate(lines or []):
        if isinstance(ln, tuple) and len(ln) == 2 and isinstance(ln[0], str):
            names.append(ln[0])
            polylines.append(np.asarray(ln[1], float))
        else:
            names.append(f"line{k}")
            polylines.append(np.asarray(ln, float))
    if len(polylines) != result.line_crossed.shape[1]:
        raise InputError("lines", len(polylines), f"the {result.line_crossed.shape[1]} evaluation lines of the run")
    files = []

    # --- rasters
    def tif(name, data, dtype="float32"):
        p = out / "rasters" / f"{name}.tif"
        tio.write_geotiff(p, Raster(data, g), crs=crs, dtype=dtype)
        files.append(p)

    tif("pass_count", result.pass_count.astype(np.int32), "int32")
    tif("pass_frequency", result.pass_frequency)
    tif("energy_max", result.energy_max)
    tif("height_max", result.height_max)
    for col, label in (("energy", "energy"), ("height", "height")):
        st = cell_statistics(result, col, tuple(percentiles))
        for key, arr in st.items():
            tif(f"{label}_{key}", arr)
    e_stats = cell_statistics(result, "energy", (95,))

    # --- stop points
    n = result.n_boulders
    names_r = result.reason_names()
    stops = pd.DataFrame({"boulder": np.arange(n), "reason": names_r,
                          "x": result.stop_position[:, 0], "y": result.stop_position[:, 1],
                          "z": result.stop_position[:, 2], "t": result.stop_time,
                          "x0": result.release_position[:, 0], "y0": result.release_position[:, 1],
                          "z0": result.release_position[:, 2],
                          "runout": np.hypot(result.stop_position[:, 0] - result.release_position[:, 0],
                                             result.stop_position[:, 1] - result.release_position[:, 1]),
                          "radius": result.radius, "volume": 4.0 / 3.0 * np.pi * result.radius ** 3,
                          "mass": result.mass, "n_impacts": result.n_impacts, "max_energy": result.max_energy})
    stops.to_csv(out / "stops.csv", index=False)
    files.append(out / "stops.csv")
    ok = np.isfinite(result.stop_position).all(1)
    feats = [_feature({"type": "Point", "coordinates": [float(r.x), float(r.y), float(r.z)]},
                      {"boulder": int(r.boulder), "reason": r.reason, "t": r.t, "runout": r.runout,
                       "volume": r.volume, "n_impacts": int(r.n_impacts), "max_energy": r.max_energy})
             for r in stops[ok].itertuples(index=False)]
    _write_geojson(out / "stops.geojson", feats, crs)
    files.append(out / "stops.geojson")

    # --- evaluation lines
    rows = []
    summary = []
    for k, name in enumerate(names):
        cr = result.line_crossed[:, k]
        b = np.nonzero(cr)[0]
        xy = result.line_first_xy
        for i in b:
            x1, y1 = (np.nan, np.nan) if xy is None else xy[i, k]
            rows.append((name, k, int(i), result.line_hmax[i, k], result.line_ecmax[i, k],
                         result.line_first_time[i, k], x1, y1, result.radius[i], result.mass[i]))
        h, e = result.line_hmax[b, k], result.line_ecmax[b, k]
        summary.append({"line": name, "n_crossed": int(cr.sum()), "fraction": float(cr.mean()) if n else 0.0,
                        **_stats(h, "H_max"), **_stats(e, "Ec_max")})
    pd.DataFrame(rows, columns=["line", "line_index", "boulder", "H_max", "Ec_max", "t_first", "x_first",
                                "y_first", "radius", "mass"]).to_csv(out / "lines.csv", index=False)
    pd.DataFrame(summary, columns=["line", "n_crossed", "fraction", "H_max_mean", "H_max_p50", "H_max_p95",
                                   "H_max_p99", "H_max_max", "Ec_max_mean", "Ec_max_p50", "Ec_max_p95",
                                   "Ec_max_p99", "Ec_max_max"]).to_csv(out / "lines_summary.csv", index=False)
    files += [out / "lines.csv", out / "lines_summary.csv"]
    _write_geojson(out / "lines.geojson",
                   [_feature({"type": "LineString", "coordinates": p.tolist()}, {"name": nm, **s})
                    for nm, p, s in zip(names, polylines, summary)], crs)
    files.append(out / "lines.geojson")
    hist_rows = []
    for k, name in enumerate(names):
        for var, arr in (("H_max", result.line_hmax[:, k]), ("Ec_max", result.line_ecmax[:, k])):
            a = arr[np.isfinite(arr)]
            if a.size:
                cnt, edges = np.histogram(a, bins=histogram_bins)
                hist_rows += [(name, var, edges[i], edges[i + 1], int(cnt[i])) for i in range(len(cnt))]
    pd.DataFrame(hist_rows, columns=["line", "variable", "low", "high", "count"]).to_csv(
        out / "lines_histograms.csv", index=False)
    files.append(out / "lines_histograms.csv")

    # --- trajectories (VTK)
    import meshio
    gval = float(result.settings.get("g", 9.81))
    paths = result.paths[result.paths.boulder < trajectories] if trajectories is not None else result.paths
    P, PD, C = _dense_paths(paths, gval)
    mesh = meshio.Mesh(P, [("line", C.astype(np.int64))] if len(C) else [("line", np.zeros((0, 2), np.int64))],
                       point_data={"boulder": PD[:, 0].astype(np.int32), "time": PD[:, 1], "speed": PD[:, 2],
                                   "velocity": PD[:, 3:6]})
    meshio.write(out / "trajectories.vtu", mesh)
    files.append(out / "trajectories.vtu")

    # --- contour
    freq = Raster(result.pass_frequency, g)
    cont = contour_lines(freq, contour_level)
    _write_geojson(out / "contour.geojson",
                   [_feature({"type": "MultiLineString", "coordinates": [c.tolist() for c in cont]},
                             {"pass_frequency": contour_level})], crs)
    files.append(out / "contour.geojson")

    # --- maps
    if png:
        files += _maps(out, result, terrain, freq, e_stats["p95"], cont, polylines, names, contour_level,
                       histogram_bins)

    # --- manifest
    from rockpipe import __version__
    in_hash = {}
    for role, p in (inputs or {}).items():
        p = Path(p)
        in_hash[role] = {"path": str(p.resolve()), "sha256": sha256(p), "bytes": p.stat().st_size}
    counts = {r: 0 for r in REASONS[1:]}
    counts.update(result.reason_counts())
    runout = stops.loc[stops.reason == "stopped", "runout"].to_numpy()
    manifest = {
        "rockpipe_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "python": platform.python_version(),
        "seed": int(result.seed),
        "n_boulders": int(n),
        "settings": _jsonable(result.settings),
        "scenario": _jsonable(scenario) if scenario is not None else None,
        "inputs": in_hash,
        "end_reasons": counts,
        "n_impacts": int(result.n_impacts.sum()),
        "n_clamped": int(result.n_clamped),
        "n_capped": int(getattr(result, "n_capped", 0)),
        "runout_stopped": ({"p5": float(np.percentile(runout, 5)), "p50": float(np.percentile(runout, 50)),
                            "p95": float(np.percentile(runout, 95)), "max": float(runout.max())}
                           if runout.size else None),
        "lines": summary,
        "grid": {"x0": g.x0, "y0": g.y0, "dx": g.dx, "dy": g.dy, "ncols": g.ncols, "nrows": g.nrows,
                 "crs": _crs_text(crs), "transform": list(tio.grid_transform(g))[:6],
                 "kind": ("dem" if terrain.dem_spec is not None and g == terrain.dem_spec else
                          "dem-quads (offset by half a cell from the input DEM)" if terrain.dem_spec is not None
                          else "mesh buckets")},
        "contour_level": contour_level,
        "percentiles": list(percentiles),
        "timings": {**(timings or {}), "write_outputs": round(time.perf_counter() - t_start, 3)},
        "files": {str(p.relative_to(out)): sha256(p) for p in files},
    }
    tmp = out / f".{MANIFEST}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(_jsonable(manifest), indent=2, sort_keys=True))
    os.replace(tmp, out / MANIFEST)
    return manifest


def _maps(out: Path, result, terrain: TriSurface, freq: Raster, e95, cont, polylines, names, level, bins):
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    g = freq.spec
    ext = (g.x0, g.x0 + g.ncols * g.dx, g.y0, g.y0 + g.nrows * g.dy)
    xc, yc = g.centres()
    X, Y = np.meshgrid(xc, yc)
    Z = terrain.height_at(X, Y)
    files = []

    def base(ax):
        if np.isfinite(Z).any():
            ax.contour(X, Y, Z, levels=15, colors="0.6", linewidths=0.4)
        for c in cont:
            ax.plot(c[:, 0], c[:, 1], color="red", lw=1.2)
        for p, nm in zip(polylines, names):
            ax.plot(p[:, 0], p[:, 1], color="blue", lw=1.5)
            ax.annotate(nm, p[0], color="blue", fontsize=7)
        st = result.stop_position[result.reason == 1]
        ax.plot(st[:, 0], st[:, 1], ".", ms=1, color="k", alpha=0.4)
        r0 = result.release_position
        ax.plot(r0[:, 0], r0[:, 1], "^", ms=2, color="green", alpha=0.3)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_aspect("equal")
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.tick_params(axis="x", labelrotation=30)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")

    for name, data, label, norm in (
            ("map_frequency.png", np.where(freq.data > 0, freq.data, np.nan), "pass frequency [-]", "log"),
            ("map_energy.png", e95, "95th percentile of kinetic energy [J]", "log")):
        fig, ax = plt.subplots(figsize=(8, 6.5))
        finite = data[np.isfinite(data) & (data > 0)]
        nrm = LogNorm(vmin=finite.min(), vmax=finite.max()) if finite.size and finite.min() < finite.max() else None
        im = ax.imshow(data, origin="lower", extent=ext, cmap="viridis", norm=nrm, interpolation="nearest")
        fig.colorbar(im, ax=ax, label=label, shrink=0.75)
        base(ax)
        ax.set_title(f"{label}, {result.n_boulders} boulders\nred: {100 * level:g} % pass-frequency contour",
                     fontsize=9)
        fig.tight_layout()
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
        files.append(out / name)
    if names:
        fig, axes = plt.subplots(len(names), 2, figsize=(9, 2.8 * len(names)), squeeze=False)
        for k, nm in enumerate(names):
            for ax, arr, lab in ((axes[k, 0], result.line_hmax[:, k], "H^max [m]"),
                                 (axes[k, 1], result.line_ecmax[:, k], "Ec^max [J]")):
                a = arr[np.isfinite(arr)]
                if a.size:
                    ax.hist(a, bins=bins, color="0.4")
                ax.set_xlabel(lab)
                ax.set_ylabel("boulders")
                ax.set_title(f"{nm}: {a.size} crossings", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "lines_histograms.png", dpi=110)
        plt.close(fig)
        files.append(out / "lines_histograms.png")
    return files
