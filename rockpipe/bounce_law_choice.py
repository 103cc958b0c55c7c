"""The main job's bounce-law choice: which posterior the trajectory stage simulates with.

The scenario's boulders and soils say which grain shapes and which R_b/R_m the law must cover
(:func:`needed_rb_rm`, from the release volumes drawn with :data:`RB_RANGE_SEED`). The main job then
takes, in this order (:func:`choose_bounce_law`):

1. its own fit, when it covers every (grain shape, R_b/R_m) needed;
2. the posterior library shipped in ``rockpipe/data`` (:func:`find_shipped_library`), when it has the
   shapes or their 2D analogue (:data:`SHAPE_ANALOGUES`: discs for spheres), R_b/R_m clamped to its
   nodes with a note where it does not cover;
3. its own fit as a one-node law for every soil (a stand-in, said so in the report).

The zones are relabelled to the law's shape keys (:func:`relabel_zones`). The description returned
with the law (``info``) goes into the trajectory stage's record and the report.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .errors import InputError

#: Where a shipped posterior library (folder with index.json) is looked for.
DATA_DIR = Path(__file__).resolve().parent / "data"
#: Seed of the volume draw that gives the scenario's R_b/R_m range (law selection only).
RB_RANGE_SEED = 0
#: Central share of the boulder volumes whose R_b/R_m the law must cover.
RB_RANGE_QUANTILES = (0.01, 0.99)


def volume_to_radius(volume):
    """Radius [m] of a sphere of ``volume`` [m^3]."""
    return np.cbrt(3.0 * np.asarray(volume, float) / (4.0 * np.pi))


def needed_rb_rm(soils: dict, release, seed: int = RB_RANGE_SEED, n: int = 20_000) -> dict:
    """``{grain_shape: (lo, hi)}``: R_b/R_m of the central 98 % of the release volumes on each soil.

    The volumes are drawn from the release's own distribution with ``seed`` (recorded in the report).
    """
    radius = volume_to_radius(release.sample_volumes(n, np.random.default_rng(seed)))
    lo_r, hi_r = np.quantile(radius, RB_RANGE_QUANTILES)
    out: dict = {}
    for soil in soils.values():
        lo, hi = lo_r / soil.mean_radius, hi_r / soil.mean_radius
        a, b = out.get(soil.grain_shape, (np.inf, -np.inf))
        out[soil.grain_shape] = (float(min(a, lo)), float(max(b, hi)))
    return out


#: The grain shape of the 2D DEM that stands for a scenario's shape when no posterior has that shape
#: (discs are the 2D section of spheres; the paper's own DEM is 2D).
SHAPE_ANALOGUES = {"sphere": "disc"}


def library_range(index: dict, shape: str) -> tuple[float, float] | None:
    """Fitted R_b/R_m range of ``shape`` in a library index (None: shape not fitted)."""
    r = [float(e["rb_rm"]) for e in index.values() if str(e.get("grain_shape")) == shape and e.get("rb_rm") is not None]
    return (min(r), max(r)) if r else None


def shape_map(index: dict, needed: dict) -> dict:
    """``{scenario shape: library shape or None}``: the shape itself if fitted, else its 2D analogue if fitted."""
    out = {}
    for shape in needed:
        if library_range(index, shape) is not None:
            out[shape] = shape
        elif SHAPE_ANALOGUES.get(shape) and library_range(index, SHAPE_ANALOGUES[shape]) is not None:
            out[shape] = SHAPE_ANALOGUES[shape]
        else:
            out[shape] = None
    return out


def covers(index: dict, needed: dict, shapes: dict | None = None) -> bool:
    """Whether a library index covers every needed shape (or its mapped shape) over its needed R_b/R_m range."""
    shapes = shapes or {s: s for s in needed}
    for shape, (lo, hi) in needed.items():
        rng = library_range(index, shapes.get(shape) or shape)
        if rng is None or lo < rng[0] or hi > rng[1]:
            return False
    return True


def find_shipped_library(data_dir: Path = DATA_DIR) -> Path | None:
    """The posterior library shipped in ``rockpipe/data`` (``rockpipe.data.shipped_library_path``), or None."""
    try:
        from .data import shipped_library_path
        return shipped_library_path()
    except (ImportError, FileNotFoundError):
        pass
    if not Path(data_dir).is_dir():
        return None
    found = sorted(p.parent for p in Path(data_dir).glob("**/index.json"))
    return found[0] if found else None


def describe_library(lib, shapes: dict, needed: dict) -> str:
    """One line on the nodes a law uses and the R_b/R_m the scenario needs."""
    parts = []
    for shape in sorted({v for v in shapes.values() if v}):
        es = [e for e in lib.index.values() if str(e.get("grain_shape")) == shape and e.get("rb_rm") is not None]
        rs = sorted({float(e["rb_rm"]) for e in es})
        pors = sorted({round(float(e["porosity"]), 3) for e in es if e.get("porosity") is not None})
        pts = sorted({int(e["n_points"]) for e in es if e.get("n_points")})
        parts.append(f"{shape} grains at R_b/R_m {', '.join(f'{r:g}' for r in rs)}"
                     + (f" (porosity {', '.join(f'{p:g}' for p in pors)})" if pors else "")
                     + (f", {'/'.join(str(n) for n in pts)} impact points per node" if pts else ""))
    need = ", ".join(f"{s} grains at R_b/R_m {a:.2f}-{b:.2f}" for s, (a, b) in needed.items())
    return f"{'; '.join(parts)}; the scenario needs {need}"


def _library_law(lib, shapes: dict, porosity: dict):
    """``lib.to_bounce_law`` on the mapped shapes; one porosity per shape, the scenario's if several."""
    wanted = sorted({v for v in shapes.values() if v})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)    # clamping / porosity notes go into the report instead
        try:
            return lib.to_bounce_law(grain_shapes=wanted)
        except InputError:
            por = {v: porosity.get(k) for k, v in shapes.items() if v and porosity.get(k) is not None}
            return lib.to_bounce_law(grain_shapes=wanted, porosity=por or None)


def choose_bounce_law(fit_folder: Path, soils: dict, needed: dict, shipped: Path | None) -> tuple:
    """The trajectory stage's bounce law, the grain-shape map and a description of where the law comes from.

    Order: the demo's own fit when it covers every (grain shape, R_b/R_m) the scenario needs; else the
    shipped posterior library when it has the shapes (or their 2D analogue, :data:`SHAPE_ANALOGUES`;
    R_b/R_m clamped with a note where it does not cover); else the demo's fit as a one-node law for
    every soil (a stand-in, said so in the report). Returns ``(law, {scenario shape: law shape}, info)``.
    """
    from .bouncing.library import PosteriorLibrary
    from .trajectory.bounce import MatrixBounceLaw

    porosity = {s.grain_shape: s.extra.get("porosity") for s in soils.values()}
    fit = PosteriorLibrary.load(fit_folder)
    info = {"needed_rb_rm": needed, "scenario_grain_shapes": sorted(needed), "scenario_porosity": porosity}
    identity = {s: s for s in needed}
    if covers(fit.index, needed):
        info.update(source="demo fit", library=str(fit_folder), substitute=False, shape_map=identity,
                    description=describe_library(fit, identity, needed),
                    note="The demo's own posterior covers the scenario's grain shape and R_b/R_m range.")
        return _library_law(fit, identity, porosity), identity, info
    if shipped is not None:
        lib = PosteriorLibrary.load(shipped)
        shapes = shape_map(lib.index, needed)
        if all(shapes.values()):
            ranges = {s: library_range(lib.index, shapes[s]) for s in needed}
            analogue = {s: v for s, v in shapes.items() if v != s}
            full = covers(lib.index, needed, shapes)
            notes = ["The shipped posterior library (rockpipe/data) is used."]
            if analogue:
                notes.append("No posterior has the scenario's " + ", ".join(analogue) + " grains: "
                             + ", ".join(f"{s} soils use the {v}-grain posterior (the 2D DEM analogue)"
                                         for s, v in analogue.items()) + ".")
            if not full:
                notes.append(f"It does not cover all of the needed R_b/R_m {needed} (fitted {ranges}): outside "
                             f"the fitted range R_b/R_m is clamped to the nearest node.")
            # a 2D-analogue shape is the paper's own practice (2D DEM for a 3D slope): noted, not a stand-in
            info.update(source="shipped library", library=str(shipped), substitute=False, analogue=analogue,
                        description=describe_library(lib, shapes, needed),
                        shape_map=shapes, library_ranges=ranges, covers=full, note=" ".join(notes))
            return _library_law(lib, shapes, porosity), shapes, info
    cid = fit.config_ids[0]
    e = fit.index[cid]
    M, S = fit.draws(cid)
    nodes = {(shape, float(e["rb_rm"])): (M, S) for shape in needed}
    why = "no library is shipped in rockpipe/data" if shipped is None else \
        f"the shipped library ({shipped}) has no posterior for these grains"
    info.update(source="demo fit (one-node stand-in)", library=str(fit_folder), substitute=True, shape_map=identity,
                description=describe_library(fit, {e.get("grain_shape"): e.get("grain_shape")}, needed),
                fitted={"grain_shape": e.get("grain_shape"), "rb_rm": e.get("rb_rm"), "porosity": e.get("porosity")},
                note=(f"No posterior covers the scenario ({', '.join(f'{s} at R_b/R_m {a:.2f}-{b:.2f}' for s, (a, b) in needed.items())}) "
                      f"and {why}: the demo's own fit ({e.get('grain_shape')} grains, R_b/R_m = {e.get('rb_rm'):g}, "
                      f"porosity {e.get('porosity'):.3f}) is used as a one-node law for every soil, every R_b/R_m "
                      f"clamped to {e.get('rb_rm'):g}. The hazard numbers below are those of that stand-in law."))
    return MatrixBounceLaw(nodes), identity, info


def relabel_zones(zones, shapes: dict):
    """The zones with each soil's grain shape replaced by ``shapes[shape]`` (the law's shape key)."""
    from .trajectory.zones import SoilParams, Zones
    if all(k == v for k, v in shapes.items()):
        return zones
    soils = {int(z): SoilParams(s.mean_radius, shapes.get(s.grain_shape) or s.grain_shape, dict(s.extra))
             for z, s in zip(zones.ids.tolist(), zones.soils)}
    return Zones(zones.raster, soils, default=zones.default)
