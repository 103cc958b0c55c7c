"""Batch trajectory simulation: :func:`simulate` and :class:`SimulationResult`.

All boulders advance together, one bucket step per iteration (an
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

from rockpipe.errors import InputError

from . import ballistic as bl
from .bounce import DEVIATION_CLASSES, BounceLaw, incident_frame, reflect, sample_deviation
from .grid import GridSpec
from .terrain import TriSurface
from .zones import Release, Zones

#: Stop reasons (index = code stored in :attr:`SimulationResult.reason`).
REASONS = ("active", "stopped", "left_terrain", "step_limit", "invalid_start")
STOPPED, LEFT, STEP_LIMIT, INVALID = 1, 2, 3, 4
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
        Impacts per boulder.
    max_energy : ndarray
        Maximum translational kinetic energy along the path [J].
    impacts : pandas.DataFrame
        One row per impact: boulder, t [s], x, y, z [m], vin_*, vre_* [m/s],
        Vin_t, Vin_n, Vin_w, Vre_t, Vre_n, Vre_w [m/s], rb_rm [-], zone,
        delta [deg], rolled, E_in, E_out [J] (translational + rotational).
    paths : pandas.DataFrame
        Samples for the first ``record_paths`` boulders: boulder, t [s], x, y,
        z [m], vx, vy, vz [m/s], kind (0 bucket entry along a flight, 1 impact
        (after-impact velocity), 2 end).
    cell_grid : GridSpec
        Grid of the per-cell arrays (the terrain bucket grid).
    pass_count : ndarray (nrows, ncols) of int
        Number of boulders that passed over each cell.
    energy_max, height_max : ndarray (nrows, ncols)
        Maximum translational kinetic energy [J] and passing height [m] per cell (NaN = never passed).
    cell_records : pandas.DataFrame
        One row per (cell, boulder): cell (flat index j*ncols+i), boulder,
        energy [J], height [m] (maxima of that boulder in that cell), for
        means and percentiles (:func:`cell_statistics`).
    line_crossed, line_hmax, line_ecmax, line_first_time : ndarray (n, n_lines)
        Evaluation-line crossings: crossed at least once, H^max [m],
        Ec^max [J] (translational) over the crossings, first crossing time [s].
    n_clamped : int
        Impacts whose R_b/R_m was clamped to the fitted range of the law.
    settings : dict
        Run settings.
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


def simulate(terrain: TriSurface, zones: Zones, release: Release, bounce_law: BounceLaw, n_boulders: int,
             seed: int = 0, *, lines=None, use_posterior_mean: bool = False, deviation: bool = True,
             deviation_classes=DEVIATION_CLASSES, clamp_deviation: bool = True, vn_min: float = 0.05,
             stop_energy: float | None = None, stop_speed: float = 0.3, max_impacts: int = 5000,
             max_steps: int = 200_000, record_paths: int = 100, rolling: str = "friction",
             vn_roll: float = 1.0, mu_roll: float = 0.3, vn_hop: float = 0.3, g: float = bl.G,
             record_impacts: int | None = None, engine: str = "auto", workers: int | None = None, chunk_size: int = 1024,
             progress=None) -> SimulationResult:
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
        Contacts with ``|v_n_in| < vn_roll`` [m/s]: ``"law"`` applies the
        bounce law as at any impact (plus the minimum hop); ``"friction"``
        treats them as rolling: ``v_t_re = max(v_t_in - mu_roll g n_z dt, 0)``
        with ``dt`` the duration of the preceding hop [s], ``v_n_re = vn_hop``,
        spin of rolling without slip, scaled so the total kinetic energy
        does not increase.
    vn_roll : float
        Incident normal speed below which a contact is rolling [m/s].
    mu_roll : float
        Rolling-resistance coefficient (tangent of the rolling friction angle) [-].
    vn_hop : float
        Normal take-off speed of a rolling hop [m/s] (hop height vn_hop^2 / 2g).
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
        Threads of the compiled kernel (default: all cores numba sees).
    chunk_size : int
        Boulders per kernel call (memory of the per-boulder output slots).
    progress : callable, optional
        ``progress(k)`` is called with the number of boulders finished since the last call.

    Returns
    -------
    SimulationResult
    """
    if vn_min <= 0:
        raise InputError("vn_min", vn_min, "> 0 m/s")
    if rolling not in ("friction", "law"):
        raise InputError("rolling", rolling, "'friction' or 'law'")
    if engine not in ("auto", "numba", "numpy"):
        raise InputError("engine", engine, "'auto', 'numba' or 'numpy'")
    from . import fast
    if engine == "numba":
        if not fast.available():
            raise InputError("engine", engine, "'numpy' (numba is not installed: pip install numba)")
        if not fast.supports(bounce_law):
            raise InputError("engine", engine, f"'numpy' for a {type(bounce_law).__name__} (the compiled kernel "
                                               "implements MatrixBounceLaw and ClassicalBounceLaw)")
    compiled = engine == "numba" or (engine == "auto" and fast.available() and fast.supports(bounce_law))
    rng = np.random.default_rng(seed)
    n = int(n_boulders)
    surf = terrain
    grid = surf.buckets
    ncell = grid.ncols * grid.nrows
    bounce_law.n_clamped = 0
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
    reason[bad] = INVALID
    stop_pos[bad] = p0[bad]
    stop_time[bad] = 0.0
    S0, S1, seg_line = _line_segments(lines)
    nl = int(seg_line.max()) + 1 if seg_line.size else 0
    l_cross = np.zeros((n, nl), bool)
    l_h = np.full((n, nl), np.nan)
    l_e = np.full((n, nl), np.nan)
    l_t = np.full((n, nl), np.nan)
    cell_rows, imp_rows, path_rows = [], [], []
    if record_paths:
        rec = np.nonzero(~bad[:record_paths])[0]
        path_rows.append(np.column_stack([rec, t0[rec], p0[rec], v0[rec], np.zeros(len(rec))]))

    if compiled:
        res = fast.run(surf, zones, bounce_law, p0, v0, radius, mass, params, seed, S0=S0, S1=S1,
                       seg_line=seg_line, nl=nl, deviation=deviation, deviation_classes=deviation_classes,
                       clamp_deviation=clamp_deviation, vn_min=vn_min, stop_energy=stop_energy,
                       stop_speed=stop_speed, max_impacts=max_impacts, max_steps=max_steps,
                       record_paths=record_paths, record_impacts=record_impacts, rolling=rolling, vn_roll=vn_roll, mu_roll=mu_roll, vn_hop=vn_hop,
                       g=g, workers=workers, chunk_size=chunk_size, progress=progress)
        reason, stop_pos, stop_time, n_imp = res["reason"], res["stop_pos"], res["stop_time"], res["n_imp"]
        max_energy = res["max_energy"]
        l_cross, l_h, l_e, l_t = res["l_cross"], res["l_h"], res["l_e"], res["l_t"]
        cell_rows = [res["cell"]]
        imp_rows = [res["impacts"]]
        path_rows = [res["paths"]]
        act = np.zeros(0, np.int64)
    else:
        act = np.nonzero(reason == 0)[0]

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
        np.fmin.at(tv, flat, t0[b] + tc)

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
        cell_rows.append((bk.astype(np.int64) * n + act, E_seg, H_seg))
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
            v_re, om_re, V_in, V_re, rolled = reflect(vi, omega[idx], nrm, A, radius[idx], delta, rng,
                                                      vn_min=vn_min, clamp=clamp_deviation)
            if rolling == "friction":
                roll = np.abs(V_in[:, 1]) < vn_roll
                if roll.any():
                    tdir, vt_in, _ = incident_frame(vi[roll], nrm[roll])
                    vt_new = np.maximum(vt_in - mu_roll * g * nrm[roll, 2] * th[roll], 0.0)
                    v_re[roll] = vt_new[:, None] * tdir + vn_hop * nrm[roll]
                    om_re[roll] = (-vt_new / radius[idx[roll]])[:, None] * np.cross(tdir, nrm[roll])
                    V_re[roll] = np.column_stack([vt_new, np.full(roll.sum(), vn_hop), -vt_new])
                    delta[roll] = 0.0
                    rolled = rolled | roll
                    ri = idx[roll]
                    e_in = 0.5 * mass[ri] * (vi[roll] ** 2).sum(1) + 0.5 * inertia[ri] * (omega[ri] ** 2).sum(1)
                    e_out = 0.5 * mass[ri] * (v_re[roll] ** 2).sum(1) + 0.5 * inertia[ri] * (om_re[roll] ** 2).sum(1)
                    f = np.sqrt(np.minimum(1.0, e_in / np.maximum(e_out, 1e-300)))
                    v_re[roll] *= f[:, None]
                    om_re[roll] *= f[:, None]
                    V_re[roll] *= f[:, None]
            elif rolling != "law":
                raise InputError("rolling", rolling, "'friction' or 'law'")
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
            # a rolling hop's own normal take-off speed does not keep a boulder going
            E_chk = E_out - np.where(rolled & (rolling == "friction"),
                                     0.5 * mass[idx] * np.einsum("ij,ij->i", v_re, nrm) ** 2, 0.0)
            stop = E_chk < thr
            if stop.any():
                s_idx = idx[stop]
                finish(s_idx, STOPPED, np.zeros(len(s_idx)))
            go = idx[~stop]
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
    # --- reduce the per-cell rows to one row per (cell, boulder)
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
    cells, boulders = ukey // n, ukey % n
    cell_df = pd.DataFrame({"cell": cells, "boulder": boulders, "energy": Em, "height": Hm})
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
                    rolling=rolling, vn_roll=vn_roll, mu_roll=mu_roll, vn_hop=vn_hop, g=g, bounce_law=type(bounce_law).__name__)
    return SimulationResult(seed=seed, reason=reason, stop_position=stop_pos, stop_time=stop_time,
                            release_position=pos, radius=radius, mass=mass, n_impacts=n_imp,
                            max_energy=max_energy, impacts=imp, paths=paths, cell_grid=grid,
                            pass_count=pass_count, energy_max=e_max.reshape(grid.nrows, grid.ncols),
                            height_max=h_max.reshape(grid.nrows, grid.ncols), cell_records=cell_df,
                            line_crossed=l_cross, line_hmax=l_h, line_ecmax=l_e, line_first_time=l_t,
                            n_clamped=int(bounce_law.n_clamped), settings=settings)
