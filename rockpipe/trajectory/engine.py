"""Batch trajectory simulation: :func:`simulate` and :class:`SimulationResult`.

The compiled kernel (:mod:`.kernel`, driven by :mod:`.fast`, threads or Dask) is the default engine; the
numpy event loop below serves any :class:`BounceLaw` (its rolling phases use the kernel's ``roll``).
In the numpy loop all boulders advance together, one bucket step per iteration (an
asynchronous event loop vectorised with numpy): each active boulder tests
the triangles of its current bucket for the exact first impact of its
current parabola; boulders that hit bounce (the operator is applied, see
:func:`rockpipe.trajectory.bounce.reflect`) and start a new flight, the
others move to the next bucket. Boulders are points (their centre); the
passing height is the vertical height of the centre above the terrain.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from rockpipe.checks import check_range
from rockpipe.errors import InputError

from . import ballistic as bl
from .bounce import DEVIATION_CLASSES, BounceLaw, incident_frame, reflect, sample_deviation
from .grid import GridSpec
from .terrain import TriSurface
from .zones import Release, Zones

#: Stop reasons (index = code stored in :attr:`SimulationResult.reason`).
REASONS = ("active", "stopped", "left_terrain", "step_limit", "invalid_start", "hole")
STOPPED, LEFT, STEP_LIMIT, INVALID, HOLE = 1, 2, 3, 4, 5
#: Vertical lift of the launch point after an impact [m] (keeps it above its own triangle).
LIFT = 1e-6


@dataclass
class SimulationResult:
    """Everything a run produces (arrays per boulder have length ``n_boulders``).

    Attributes
    ----------
    seed : int
        Seed of the numpy Generator.
    reason : ndarray of int
        Stop reason code per boulder, see :data:`REASONS` / :meth:`reason_names`.
    stop_position : ndarray (n, 3)
        Final position [m] (impact point when stopped, exit point when left).
    stop_time : ndarray
        Time of the end of the trajectory [s].
    release_position : ndarray (n, 3)
        Start position [m].
    radius, mass : ndarray
        Boulder radius [m] and mass [kg].
    n_impacts : ndarray of int
        Impacts per boulder (bounces and rolling onsets).
    max_energy : ndarray
        Maximum translational kinetic energy along the path [J].
    impacts : pandas.DataFrame
        One row per impact: boulder, t [s], x, y, z [m], vin_*, vre_* [m/s],
        Vin_t, Vin_n, Vin_w, Vre_t, Vre_n, Vre_w [m/s], rb_rm [-], zone,
        delta [deg], rolled (rolling onset: ``Vre_n = 0``; or a rebound raised to
        ``vn_min``), E_in, E_out [J] (translational + rotational).
    paths : pandas.DataFrame
        Samples for the first ``record_paths`` boulders: boulder, t [s], x, y,
        z [m], vx, vy, vz [m/s], kind (0 bucket entry along a flight, 1 start of a
        flight (after a bounce or a rolling take-off), 2 end, 3 start of a rolling
        step, straight to the next sample).
    cell_grid : GridSpec
        Grid of the per-cell arrays (the terrain bucket grid).
    pass_count : ndarray (nrows, ncols) of int
        Number of boulders that passed over each cell.
    energy_max, height_max : ndarray (nrows, ncols)
        Maximum translational kinetic energy [J] and passing height [m] per cell (NaN = never passed).
    cell_records : pandas.DataFrame
        One row per (cell, boulder), sorted by boulder then cell: cell (flat index j*ncols+i), boulder,
        energy [J], height [m] (maxima of that boulder in that cell), for
        means and percentiles (:func:`cell_statistics`).
    line_crossed, line_hmax, line_ecmax, line_first_time : ndarray (n, n_lines)
        Evaluation-line crossings: crossed at least once, H^max [m],
        Ec^max [J] (translational) over the crossings, first crossing time [s].
    line_first_xy : ndarray (n, n_lines, 2) or None
        Where the boulder first crossed each line: x, y [m] (NaN: never crossed).
    n_clamped : int
        Impacts whose R_b/R_m was clamped to the fitted range of the law.
    n_capped : int
        Bounces whose reflected velocity was scaled by the energy cap (``energy_cap=True``) [-].
    settings : dict
        Run settings.
    n_steps : ndarray of int
        Events per boulder (flight cell steps and rolling steps) [-].
    """

    seed: int
    reason: np.ndarray
    stop_position: np.ndarray
    stop_time: np.ndarray
    release_position: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    n_impacts: np.ndarray
    max_energy: np.ndarray
    impacts: pd.DataFrame
    paths: pd.DataFrame
    cell_grid: GridSpec
    pass_count: np.ndarray
    energy_max: np.ndarray
    height_max: np.ndarray
    cell_records: pd.DataFrame
    line_crossed: np.ndarray
    line_hmax: np.ndarray
    line_ecmax: np.ndarray
    line_first_time: np.ndarray
    n_clamped: int
    settings: dict = field(default_factory=dict)
    n_steps: np.ndarray | None = None
    n_capped: int = 0
    line_first_xy: np.ndarray | None = None

    @property
    def n_boulders(self) -> int:
        return len(self.reason)

    def reason_names(self) -> np.ndarray:
        """Stop reason per boulder as strings."""
        return np.array(REASONS, dtype=object)[self.reason]

    def reason_counts(self) -> dict:
        """Number of boulders per stop reason."""
        names, counts = np.unique(self.reason_names(), return_counts=True)
        return dict(zip(names.tolist(), counts.tolist()))

    @property
    def pass_frequency(self) -> np.ndarray:
        """Fraction of boulders that passed over each cell [-]."""
        return self.pass_count / max(self.n_boulders, 1)


def cell_statistics(result: SimulationResult, column: str = "energy", percentiles=(50, 95, 99)) -> dict:
    """Per-cell mean and percentiles over boulders of ``energy`` [J] or ``height`` [m].

    Returns
    -------
    dict
        ``{"mean": array, "p50": array, ...}`` of shape (nrows, ncols), NaN where no boulder passed.
    """
    g = result.cell_grid
    df = result.cell_records
    out = {}
    grouped = df.groupby("cell")[column]
    for name, ser in [("mean", grouped.mean())] + [(f"p{q:g}", grouped.quantile(q / 100)) for q in percentiles]:
        a = np.full(g.ncols * g.nrows, np.nan)
        a[ser.index.to_numpy()] = ser.to_numpy()
        out[name] = a.reshape(g.nrows, g.ncols)
    return out


def _line_segments(lines):
    s0, s1, ids = [], [], []
    for k, line in enumerate(lines or []):
        p = np.asarray(line, float)
        if p.ndim != 2 or p.shape[0] < 2 or p.shape[1] != 2:
            raise InputError(f"evaluation line {k}", p.shape, "an (m >= 2, 2) polyline")
        s0.append(p[:-1])
        s1.append(p[1:])
        ids.append(np.full(len(p) - 1, k))
    if not s0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int)
    return np.concatenate(s0), np.concatenate(s1), np.concatenate(ids)


def _scheduler_address(scheduler) -> str:
    addr = getattr(getattr(scheduler, "scheduler", None), "address", None)
    return str(addr if addr is not None else scheduler)


def _release_key(release: Release) -> str:
    return "release.polygons" if release.polygons else "release.points"


def _extent_text(surf: TriSurface) -> str:
    v = surf.vertices
    return (f"terrain x in [{v[:, 0].min():.6g}, {v[:, 0].max():.6g}] m, y in [{v[:, 1].min():.6g}, "
            f"{v[:, 1].max():.6g}] m")


def check_release(release: Release, surf: TriSurface) -> None:
    """Raise :class:`InputError` if a release point or a release-area vertex is off the terrain or on a hole.

    The message names the release parameter and the terrain's extent (the area covered by the
    triangles: between the outer cell centres of a DEM).
    """
    if release.polygons:
        pts = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in release.polygons])
        inside = np.isfinite(surf.height_at(pts[:, 0], pts[:, 1]))
        if not inside.all():
            k = int(np.nonzero(~inside)[0][0])
            raise InputError("release.polygons", [float(c) for c in pts[k]],
                             f"polygon vertices on the terrain ({_extent_text(surf)}, not on a nodata hole)")
    elif release.points is not None:
        pts = np.atleast_2d(np.asarray(release.points, float))
        ok = np.isfinite(surf.height_at(pts[:, 0], pts[:, 1]))
        if not ok.all():
            k = int(np.nonzero(~ok)[0][0])
            raise InputError("release.points", [float(c) for c in pts[k]],
                             f"points on the terrain ({_extent_text(surf)}, not on a nodata hole)")


def _fell_through_hole(surf: TriSurface, reason, stop_pos) -> np.ndarray:
    """Boulders that fell through a hole: ended at the floor level over an inner hole of the surface.

    DEM: inside the vertices' xy box (any nodata cell is a hole). Mesh: inside an outer boundary loop
    (:attr:`TriSurface.outer_boundaries`), so a boulder that leaves across the outer boundary of a mesh
    whose outline is not its xy box is ``left_terrain``, one that falls through an inner gap ``hole``.
    """
    z_floor = surf.z_min - bl.FLOOR_MARGIN
    v = surf.vertices
    p = stop_pos
    with np.errstate(invalid="ignore"):
        cand = ((reason == LEFT) & (np.abs(p[:, 2] - z_floor) < 1e-6)
                & (p[:, 0] > v[:, 0].min()) & (p[:, 0] < v[:, 0].max())
                & (p[:, 1] > v[:, 1].min()) & (p[:, 1] < v[:, 1].max()))
    if surf.dem_spec is None and cand.any():
        cand[cand] = surf.within_outer_boundary(p[cand, 0], p[cand, 1])
    return cand


class _NumpyRoller:
    """Rolling phases of the numpy engine through the kernel's :func:`~.kernel.roll` (same physics)."""

    def __init__(self, surf, zones, S0, S1, seg_line, nl, vn_min, vn_roll, mu_roll, max_steps, g):
        from . import fast
        from . import kernel as kn
        self.kn = kn
        b = surf.buckets
        zk = fast._zone_arrays(zones)
        zmu, zdiss, _ = fast._ext_arrays(None, surf, zones, mu_roll)
        self.ncols = int(b.ncols)
        self.ter = (np.ascontiguousarray(surf.table, np.int64), np.ascontiguousarray(surf.plane),
                    np.ascontiguousarray(surf.p0), np.ascontiguousarray(surf.minv),
                    np.ascontiguousarray(surf.normals), np.ascontiguousarray(surf.neighbours, np.int64),
                    np.array([b.x0, b.y0, b.dx, b.dy], float), int(b.ncols), int(b.nrows))
        self.zon = zk + (int(zones.default_index), zmu, zdiss)
        self.forest = (np.full(1, -1, np.int64), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
        self.lin = (np.ascontiguousarray(S0, float), np.ascontiguousarray(S1, float),
                    np.asarray(seg_line, np.int64))
        self.nl = nl
        self.prm = (float(vn_min), float(vn_roll), int(max_steps))
        self.g = float(g)
        self.state = np.zeros(4, np.uint64)             # no random draw without forests

    def run(self, b, p, v, om, tri, t, R, m, steps, rec):
        """Roll boulder ``b`` in place (``p``, ``v``, ``om``); returns code, time, steps, cells, lines, paths, E max."""
        cap = 2048
        while True:
            pp, vv, oo = p.copy(), v.copy(), om.copy()
            st = np.array([float(t)])
            cnt = np.array([0, 0, steps], np.int64)
            lines = (np.zeros((1, self.nl), bool), np.full((1, self.nl), np.nan), np.full((1, self.nl), np.nan),
                     np.full((1, self.nl), np.nan), np.full((1, self.nl, 2), np.nan))
            cb, cE, cH = np.empty((1, cap), np.int64), np.empty((1, cap)), np.empty((1, cap))
            pb = np.empty((1, cap if rec else 0, self.kn.N_PATH_COLS))
            code = self.kn.roll(0, b, self.state.copy(), pp, vv, oo, tri, st, float(R), float(m), *self.ter,
                                *self.zon, *self.forest, np.zeros(1), *self.lin, *self.prm, bool(rec), self.g,
                                cnt, *lines, cb, cE, cH, pb)
            if cnt[0] <= cap and cnt[1] <= pb.shape[1]:
                break
            cap = int(max(cnt[0], cnt[1])) + 1
        p[:], v[:], om[:] = pp, vv, oo
        nc = int(cnt[0])
        cells = (cb[0, :nc].astype(np.int64), cE[0, :nc].copy(), cH[0, :nc].copy())
        return (int(code), float(st[0]), int(cnt[2]), cells, tuple(x[0] for x in lines), pb[0, :cnt[1]].copy(),
                float(cE[0, :nc].max(initial=0.0)))


def simulate(terrain: TriSurface, zones: Zones, release: Release, bounce_law: BounceLaw, n_boulders: int,
             seed: int = 0, *, lines=None, use_posterior_mean: bool = False, deviation: bool = True,
             deviation_classes=DEVIATION_CLASSES, clamp_deviation: bool = True, vn_min: float = 0.05,
             stop_energy: float | None = None, stop_speed: float = 0.3, max_impacts: int = 5000,
             max_steps: int = 200_000, record_paths: int = 100, rolling: str = "friction",
             vn_roll: float = 1.0, mu_roll: float = 0.3, vn_hop: float | None = None, g: float = bl.G,
             record_impacts: int | None = None, engine: str = "auto", workers: int | None = None, chunk_size: int = 1024,
             progress=None, extensions=None, scheduler=None, energy_cap: bool = True) -> SimulationResult:
    """Simulate ``n_boulders`` 3D rockfall trajectories.

    Parameters
    ----------
    terrain : TriSurface
        Terrain surface (:func:`~rockpipe.trajectory.terrain.surface_from_dem` or a mesh).
    zones : Zones
        Soil (R_m [m], grain shape) at each point.
    release : Release
        Release points/areas, volumes [m^3], density [kg/m^3], initial
        velocity [m/s], free-fall height [m].
    bounce_law : BounceLaw
        :class:`~rockpipe.trajectory.bounce.MatrixBounceLaw` or
        :class:`~rockpipe.trajectory.bounce.ClassicalBounceLaw`.
    n_boulders : int
        Number of trajectories.
    seed : int
        Seed of the numpy Generator (recorded in the result).
    lines : list of array_like (m, 2), optional
        Evaluation polylines in (x, y) [m].
    use_posterior_mean : bool
        Use the posterior mean parameters instead of one posterior draw per trajectory.
    deviation : bool
        Apply the deviation of the reflected plane.
    deviation_classes : sequence
        (low [deg], high [deg], probability) classes.
    clamp_deviation : bool
        Never rotate past the steepest-descent direction.
    vn_min : float
        Minimum reflected normal velocity [m/s]; smaller rebounds become a
        small hop ("rolling as a succession of small bounces").
    stop_energy : float, optional
        Stop when the total kinetic energy after an impact is below this [J].
    stop_speed : float
        Used when ``stop_energy`` is None: stop when ``sqrt(2 E / m)`` is below this [m/s].
    max_impacts, max_steps : int
        Per-boulder limits on impacts and bucket steps (reason ``step_limit``).
    record_paths : int
        Record path samples of boulders ``0 .. record_paths - 1``.
    rolling : {"friction", "law"}
        Contacts with ``|v_n_in| < vn_roll`` [m/s]: ``"friction"`` (default)
        starts a rolling phase (:func:`rockpipe.trajectory.kernel.roll`):
        the sphere reaches rolling without slip keeping its angular momentum
        about the contact point, then moves along the facets with the
        constant acceleration ``5/7 g (sin(slope) - mu_roll cos(slope))``
        per facet (Kirkby & Statham), back to flight when the next facet
        falls away (``v . n > vn_min``) or a concave contact is harder than
        ``vn_roll``, stopped when the speed reaches zero where friction
        holds. ``"law"`` applies the bounce law as at any impact.
    vn_roll : float
        Incident normal speed below which a contact starts rolling [m/s].
    mu_roll : float
        Rolling-resistance coefficient (tangent of the rolling friction angle) [-], the default of the
        zones; a zone's soil may set its own (``SoilParams.extra["mu_roll"]``).
    vn_hop : None
        Unused (the rolling hops it parametrised were replaced by the rolling phase); accepted so
        that old scenarios still load.
    g : float
        Gravity [m/s^2].
    record_impacts : int, optional
        Record the impacts (``result.impacts``) of boulders ``0 .. record_impacts - 1``
        only (default: all; a long slope gives hundreds of rolling hops per boulder).
    engine : {"auto", "numba", "numpy"}
        ``"numba"``: the compiled kernel (:mod:`.kernel`), one boulder per
        loop iteration, boulders spread over ``workers`` threads, one random
        stream per boulder derived from ``(seed, boulder index)`` (results do
        not depend on ``workers`` or ``chunk_size``). ``"numpy"``: the
        vectorised numpy event loop (any :class:`BounceLaw`; one random
        stream for the whole run, so its draws differ from the kernel's).
        ``"auto"`` (default): numba when it is installed and the law is a
        plain :class:`MatrixBounceLaw` or :class:`ClassicalBounceLaw`.
    workers : int, optional
        Threads of the compiled kernel (default: all cores numba sees; per Dask worker process with
        ``scheduler``).
    chunk_size : int
        Boulders per kernel call (memory of the per-boulder output slots).
    progress : callable, optional
        ``progress(k)`` is called with the number of boulders finished since the last call.
    extensions : Extensions, optional
        Optional mechanisms (:mod:`rockpipe.trajectory.extensions`: air drag, forests, zone
        dissipation); compiled kernel only. None (default) changes nothing.
    scheduler : distributed.Client or str, optional
        Run the chunks of ``chunk_size`` boulders as Dask tasks on this client / scheduler address
        (compiled kernel); same bytes as the local run for the same seed.
    energy_cap : bool
        Default True: a bounce never creates kinetic energy. After ``A V_in`` (and zone dissipation)
        the reflected ``(v_t, v_n, R_b omega)`` is scaled as a whole so that
        ``0.5 m |v|^2 + 0.5 I omega^2`` (``I = 2/5 m R_b^2``) does not exceed its value before the
        impact (:func:`~rockpipe.trajectory.bounce.cap_energy`); counted in
        :attr:`SimulationResult.n_capped`. It draws nothing, so the random streams are unchanged.
        False: exactly the paper's linear law (some draws of A gain energy).

    Returns
    -------
    SimulationResult
    """
    check_range("vn_min", vn_min, 0.0, low_open=True, unit="m/s")
    if rolling not in ("friction", "law"):
        raise InputError("rolling", rolling, "'friction' or 'law'")
    if engine not in ("auto", "numba", "numpy"):
        raise InputError("engine", engine, "'auto', 'numba' or 'numpy'")
    check_range("mu_roll", mu_roll, 0.0, 10.0)
    if not isinstance(energy_cap, (bool, np.bool_)):
        raise InputError("energy_cap", energy_cap, "true or false")
    energy_cap = bool(energy_cap)
    from . import fast
    from .extensions import Extensions
    if extensions is not None and not isinstance(extensions, Extensions):
        raise InputError("extensions", repr(extensions), "an Extensions object or None")
    ext_on = extensions is not None and extensions.active
    if engine == "numba" or ext_on or scheduler is not None:
        why = ("engine" if engine == "numba" else "extensions" if ext_on else "scheduler")
        if not fast.available():
            raise InputError(why, engine if why == "engine" else "on",
                             "'numpy' engine without extensions or scheduler (numba is not installed: pip install numba)")
        if not fast.supports(bounce_law):
            raise InputError(why, engine if why == "engine" else "on",
                             f"'numpy' engine for a {type(bounce_law).__name__} without extensions or scheduler "
                             "(the compiled kernel implements MatrixBounceLaw and ClassicalBounceLaw)")
        if engine == "numpy":
            raise InputError("engine", engine, "'numba' or 'auto' with extensions or a scheduler")
    compiled = engine == "numba" or (engine == "auto" and fast.available() and fast.supports(bounce_law))
    rng = np.random.default_rng(seed)
    n = int(check_range("n_boulders", n_boulders, 1, integer=True))
    surf = terrain
    grid = surf.buckets
    ncell = grid.ncols * grid.nrows
    bounce_law.n_clamped = 0
    check_release(release, surf)
    pos, vel, radius, mass = release.initial_state(surf, n, rng)
    inertia = 0.4 * mass * radius ** 2
    params = bounce_law.draw_parameters(rng, n, use_posterior_mean)
    omega = np.zeros((n, 3))
    p0, v0 = pos.copy(), vel.copy()
    t0 = np.zeros(n)
    reason = np.zeros(n, dtype=np.int64)
    stop_pos = np.full((n, 3), np.nan)
    stop_time = np.full(n, np.nan)
    n_imp = np.zeros(n, dtype=np.int64)
    steps = np.zeros(n, dtype=np.int64)
    max_energy = 0.5 * mass * (vel ** 2).sum(1)
    walk, on = bl.start_walk(surf, p0, v0, g)
    bad = ~on | ~np.isfinite(p0[:, 2])
    if bad.any():                       # check_release samples the release; this is a last guard
        raise InputError(_release_key(release), f"{int(bad.sum())} of {n} start points off the terrain",
                         f"start points on the terrain ({_extent_text(surf)}, not on a nodata hole)")
    S0, S1, seg_line = _line_segments(lines)
    nl = int(seg_line.max()) + 1 if seg_line.size else 0
    l_cross = np.zeros((n, nl), bool)
    l_h = np.full((n, nl), np.nan)
    l_e = np.full((n, nl), np.nan)
    l_t = np.full((n, nl), np.nan)
    l_xy = np.full((n, nl, 2), np.nan)
    cell_rows, imp_rows, path_rows = [], [], []
    if record_paths:
        rec = np.nonzero(~bad[:record_paths])[0]
        path_rows.append(np.column_stack([rec, t0[rec], p0[rec], v0[rec], np.zeros(len(rec))]))

    if compiled:
        res = fast.run(surf, zones, bounce_law, p0, v0, radius, mass, params, seed, S0=S0, S1=S1,
                       seg_line=seg_line, nl=nl, deviation=deviation, deviation_classes=deviation_classes,
                       clamp_deviation=clamp_deviation, vn_min=vn_min, stop_energy=stop_energy,
                       stop_speed=stop_speed, max_impacts=max_impacts, max_steps=max_steps,
                       record_paths=record_paths, record_impacts=record_impacts, rolling=rolling, vn_roll=vn_roll,
                       mu_roll=mu_roll, g=g, workers=workers, chunk_size=chunk_size, progress=progress,
                       extensions=extensions if ext_on else None, scheduler=scheduler, energy_cap=energy_cap)
        reason, stop_pos, stop_time, n_imp = res["reason"], res["stop_pos"], res["stop_time"], res["n_imp"]
        steps = res["n_steps"]
        max_energy = res["max_energy"]
        n_capped = int(res["n_capped"].sum())
        l_cross, l_h, l_e, l_t, l_xy = res["l_cross"], res["l_h"], res["l_e"], res["l_t"], res["l_xy"]
        cell_rows = [res["cell"]]
        imp_rows = [res["impacts"]]
        path_rows = [res["paths"]]
        act = np.zeros(0, np.int64)
    else:
        act = np.nonzero(reason == 0)[0]
        n_capped = 0
        roller = _NumpyRoller(surf, zones, S0, S1, seg_line, nl, vn_min, vn_roll, mu_roll, max_steps, g)

    def crossings(idx, T):
        """Evaluation-line crossings of the flights ``idx`` over flight times [0, T]."""
        if not nl or idx.size == 0:
            return
        a = p0[idx, :2]
        d = v0[idx, :2] * T[:, None]
        e = S1 - S0
        den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
        w = S0[None] - a[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
            u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
        ok = (den != 0) & (s >= 0) & (s <= 1) & (u >= 0) & (u <= 1)
        bi, si = np.nonzero(ok)
        if bi.size == 0:
            return
        b = idx[bi]
        tc = s[bi, si] * T[bi]
        pc = bl.position(p0[b], v0[b], tc, g)
        vc = bl.velocity(v0[b], tc, g)
        H = pc[:, 2] - surf.height_at(pc[:, 0], pc[:, 1])
        E = 0.5 * mass[b] * (vc ** 2).sum(1)
        li = seg_line[si]
        l_cross[b, li] = True
        flat = b * nl + li
        hv, ev, tv = l_h.reshape(-1), l_e.reshape(-1), l_t.reshape(-1)
        np.fmax.at(hv, flat, H)
        np.fmax.at(ev, flat, E)
        tcross = t0[b] + tc
        # the first crossing's point: of the crossings earlier than the one kept so far, the earliest
        # (ordered latest first, so a repeated index keeps the earliest in numpy's assignment order)
        earlier = ~(tcross >= tv[flat])
        order = np.argsort(-tcross[earlier], kind="stable")
        xy = l_xy.reshape(-1, 2)
        xy[flat[earlier][order]] = pc[earlier][order][:, :2]
        np.fmin.at(tv, flat, tcross)

    def finish(idx, code, T):
        reason[idx] = code
        stop_pos[idx] = bl.position(p0[idx], v0[idx], T, g)
        stop_time[idx] = t0[idx] + T
        if record_paths:
            r = idx < record_paths
            path_rows.append(np.column_stack([idx[r], stop_time[idx[r]], stop_pos[idx[r]],
                                              bl.velocity(v0[idx[r]], T[r], g), np.full(r.sum(), 2.0)]))

    while act.size:
        sub = bl.Walk(walk.i[act], walk.j[act], walk.ta[act], walk.t_floor[act])
        P0, V0 = p0[act], v0[act]
        t_hit, tri, left, (bk, ta, te) = bl.walk_one_step(surf, sub, P0, V0, g)
        walk.i[act], walk.j[act], walk.ta[act] = sub.i, sub.j, sub.ta
        steps[act] += 1
        # --- per-cell maxima on [ta, te] (energy at the ends; height at ends and per-triangle apexes)
        te_f = np.where(np.isfinite(te), te, ta)
        va, vb = bl.velocity(V0, ta, g), bl.velocity(V0, te_f, g)
        E_seg = 0.5 * mass[act] * np.maximum((va ** 2).sum(1), (vb ** 2).sum(1))
        pl = surf._plane_s[surf.table[bk]]
        t_ap = (V0[:, 2:3] - pl[..., 0] * V0[:, 0:1] - pl[..., 1] * V0[:, 1:2]) / g
        t_c = np.column_stack([ta, te_f, np.clip(np.nan_to_num(t_ap, nan=0.0), ta[:, None], te_f[:, None])])
        pc = bl.position(P0[:, None, :], V0[:, None, :], t_c, g)
        Hc = pc[..., 2] - surf.height_at(pc[..., 0], pc[..., 1])
        with np.errstate(all="ignore"):
            H_seg = np.nanmax(np.where(np.isfinite(Hc), Hc, -np.inf), axis=1)
        H_seg = np.where(np.isfinite(H_seg), H_seg, np.nan)
        cell_rows.append((act * ncell + bk.astype(np.int64), E_seg, H_seg))
        np.maximum.at(max_energy, act, E_seg)
        if record_paths:
            r = (act < record_paths) & (ta > 0)
            if r.any():
                path_rows.append(np.column_stack([act[r], t0[act[r]] + ta[r],
                                                  bl.position(P0[r], V0[r], ta[r], g), va[r],
                                                  np.zeros(r.sum())]))
        # --- flights that left the terrain
        if left.any():
            idx = act[left]
            T = np.where(np.isfinite(te[left]), te[left], walk.ta[idx])
            crossings(idx, T)
            finish(idx, LEFT, T)
        # --- impacts
        hit = np.isfinite(t_hit)
        if hit.any():
            idx = act[hit]
            th = t_hit[hit]
            crossings(idx, th)
            pi = bl.position(p0[idx], v0[idx], th, g)
            vi = bl.velocity(v0[idx], th, g)
            nrm = surf.normals[tri[hit]]
            zi = zones.zone_index(pi[:, 0], pi[:, 1])
            rb_rm = radius[idx] / zones.mean_radius[zi]
            A = bounce_law.draw_A(params[idx], zones.grain_shape[zi], rb_rm, rng)
            delta = sample_deviation(len(idx), rng, deviation_classes) if deviation else np.zeros(len(idx))
            capped = np.zeros(len(idx), bool)
            v_re, om_re, V_in, V_re, rolled = reflect(vi, omega[idx], nrm, A, radius[idx], delta, rng,
                                                      vn_min=vn_min, clamp=clamp_deviation,
                                                      energy_cap=energy_cap, capped_out=capped)
            roll = (np.abs(V_in[:, 1]) < vn_roll) if rolling == "friction" else np.zeros(len(idx), bool)
            if roll.any():
                # rolling onset: rolling without slip, angular momentum about the contact point kept
                tdir, vt_in, _ = incident_frame(vi[roll], nrm[roll])
                vr = np.maximum((vt_in - 0.4 * V_in[roll, 2]) / 1.4, 0.0)
                v_re[roll] = vr[:, None] * tdir
                om_re[roll] = (-vr / radius[idx[roll]])[:, None] * np.cross(tdir, nrm[roll])
                V_re[roll] = np.column_stack([vr, np.zeros(roll.sum()), -vr])
                delta[roll] = 0.0
                rolled = rolled | roll
                capped &= ~roll                                     # a rolling onset is not a bounce
            n_capped += int(capped.sum())
            E_in = 0.5 * mass[idx] * (vi ** 2).sum(1) + 0.5 * inertia[idx] * (omega[idx] ** 2).sum(1)
            E_out = 0.5 * mass[idx] * (v_re ** 2).sum(1) + 0.5 * inertia[idx] * (om_re ** 2).sum(1)
            n_imp[idx] += 1
            keep = slice(None) if record_impacts is None else idx < record_impacts
            imp_rows.append(np.column_stack([idx, t0[idx] + th, pi, vi, v_re, V_in, V_re, rb_rm, zones.ids[zi],
                                             delta, rolled, E_in, E_out])[keep])
            t0[idx] += th
            p0[idx] = pi + np.array([0.0, 0.0, LIFT])
            v0[idx] = v_re
            omega[idx] = om_re
            thr = stop_energy if stop_energy is not None else 0.5 * mass[idx] * stop_speed ** 2
            stop = (E_out < thr) & ~roll
            if stop.any():
                s_idx = idx[stop]
                finish(s_idx, STOPPED, np.zeros(len(s_idx)))
            # rolling phases: the same compiled routine as the kernel, one boulder at a time
            for q in np.nonzero(roll)[0]:
                bq = int(idx[q])
                p0[bq] = pi[q]
                code, T, nst, cells_q, lines_q, path_q, E_hi = roller.run(
                    bq, p0[bq], v0[bq], omega[bq], int(tri[hit][q]), t0[bq], radius[bq], mass[bq],
                    int(steps[bq]), bq < record_paths)
                t0[bq] = T
                steps[bq] = nst
                cell_rows.append((bq * ncell + cells_q[0], cells_q[1], cells_q[2]))
                max_energy[bq] = max(max_energy[bq], E_hi)
                if nl:
                    lc, lh, le, lt, lxy = lines_q
                    l_cross[bq] |= lc
                    l_h[bq] = np.fmax(l_h[bq], lh)
                    l_e[bq] = np.fmax(l_e[bq], le)
                    first = ~(lt >= l_t[bq])              # crossed first while rolling (NaN: not crossed)
                    first &= np.isfinite(lt)
                    l_xy[bq][first] = lxy[first]
                    l_t[bq] = np.fmin(l_t[bq], lt)
                if len(path_q):
                    path_rows.append(path_q)
                if code != 0:
                    finish(np.array([bq]), {1: STOPPED, 2: LEFT, 3: STEP_LIMIT}[code], np.zeros(1))
                else:
                    p0[bq, 2] += LIFT                                   # take-off: a new flight
            go = idx[reason[idx] == 0]
            if go.size:
                w2, _ = bl.start_walk(surf, p0[go], v0[go], g)
                walk.i[go], walk.j[go], walk.ta[go], walk.t_floor[go] = w2.i, w2.j, w2.ta, w2.t_floor
                if record_paths:
                    r = go < record_paths
                    path_rows.append(np.column_stack([go[r], t0[go[r]], p0[go[r]], v0[go[r]], np.ones(r.sum())]))
        # --- limits
        lim = (reason[act] == 0) & ((n_imp[act] >= max_impacts) | (steps[act] >= max_steps))
        if lim.any():
            idx = act[lim]
            finish(idx, STEP_LIMIT, np.zeros(len(idx)))
        act = act[reason[act] == 0]

    if progress is not None and not compiled:
        progress(n)
    reason = np.asarray(reason).copy()
    reason[_fell_through_hole(surf, reason, stop_pos)] = HOLE
    # --- reduce the per-cell rows to one row per (boulder, cell): sorted boulder-major, because the rows
    # already come grouped by boulder, the stable sort only has to order each boulder's few hundred cells
    if cell_rows:
        key = np.concatenate([c[0] for c in cell_rows])
        E = np.concatenate([c[1] for c in cell_rows])
        H = np.concatenate([c[2] for c in cell_rows])
        order = np.argsort(key, kind="stable")
        key, E, H = key[order], E[order], H[order]
        start = np.r_[0, np.nonzero(np.diff(key))[0] + 1]
        ukey = key[start]
        Em = np.maximum.reduceat(E, start)
        Hm = np.fmax.reduceat(H, start)
    else:
        ukey = np.zeros(0, np.int64)
        Em = Hm = np.zeros(0)
    cells, boulders = ukey % ncell, ukey // ncell
    cell_df = pd.DataFrame({"cell": cells, "boulder": boulders, "energy": Em, "height": Hm}, copy=False)
    pass_count = np.bincount(cells, minlength=ncell).reshape(grid.nrows, grid.ncols)
    e_max = np.full(ncell, -np.inf)
    h_max = np.full(ncell, -np.inf)
    np.maximum.at(e_max, cells, Em)
    np.fmax.at(h_max, cells, Hm)
    e_max[~np.isfinite(e_max)] = np.nan
    h_max[~np.isfinite(h_max)] = np.nan

    imp_cols = (["boulder", "t", "x", "y", "z", "vin_x", "vin_y", "vin_z", "vre_x", "vre_y", "vre_z",
                 "Vin_t", "Vin_n", "Vin_w", "Vre_t", "Vre_n", "Vre_w", "rb_rm", "zone", "delta", "rolled",
                 "E_in", "E_out"])
    imp_a = np.concatenate(imp_rows) if imp_rows else np.zeros((0, len(imp_cols)))
    imp = pd.DataFrame({c: imp_a[:, k] for k, c in enumerate(imp_cols)})
    imp = imp.astype({"boulder": np.int64, "zone": np.int64, "rolled": bool})
    path_cols = ["boulder", "t", "x", "y", "z", "vx", "vy", "vz", "kind"]
    paths = pd.DataFrame(np.concatenate(path_rows) if path_rows else np.zeros((0, 9)), columns=path_cols)
    paths = paths.astype({"boulder": np.int64, "kind": np.int64}).sort_values(["boulder", "t", "kind"],
                                                                               kind="stable").reset_index(drop=True)
    if bounce_law.n_clamped:
        warnings.warn(f"{bounce_law.n_clamped} impacts had R_b/R_m outside the fitted range of the bounce law "
                      "and were clamped to the nearest node", RuntimeWarning, stacklevel=2)
    settings = dict(n_boulders=n, seed=seed, engine="numba" if compiled else "numpy", use_posterior_mean=use_posterior_mean, deviation=deviation,
                    deviation_classes=tuple(deviation_classes), clamp_deviation=clamp_deviation, vn_min=vn_min,
                    stop_energy=stop_energy, stop_speed=stop_speed, max_impacts=max_impacts, max_steps=max_steps,
                    rolling=rolling, vn_roll=vn_roll, mu_roll=mu_roll, g=g, energy_cap=energy_cap,
                    bounce_law=type(bounce_law).__name__,
                    extensions=extensions.to_dict() if ext_on else None,
                    scheduler=None if scheduler is None else _scheduler_address(scheduler))
    return SimulationResult(seed=seed, reason=reason, stop_position=stop_pos, stop_time=stop_time,
                            release_position=pos, radius=radius, mass=mass, n_impacts=n_imp,
                            max_energy=max_energy, impacts=imp, paths=paths, cell_grid=grid,
                            pass_count=pass_count, energy_max=e_max.reshape(grid.nrows, grid.ncols),
                            height_max=h_max.reshape(grid.nrows, grid.ncols), cell_records=cell_df,
                            line_crossed=l_cross, line_hmax=l_h, line_ecmax=l_e, line_first_time=l_t, line_first_xy=l_xy,
                            n_clamped=int(bounce_law.n_clamped), settings=settings, n_steps=np.asarray(steps),
                            n_capped=n_capped)
