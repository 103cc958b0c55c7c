"""Driver of the compiled kernel (:mod:`rockpipe.trajectory.kernel`): packs the inputs into arrays, runs
the boulders in chunks over ``workers`` threads and unpacks the per-boulder slots.

Used by :func:`rockpipe.trajectory.engine.simulate` with ``engine="numba"`` (or ``"auto"`` when numba
is installed and the bounce law is a :class:`MatrixBounceLaw` or :class:`ClassicalBounceLaw`).
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from rockpipe.checks import check_range
from rockpipe.errors import InputError

from .ballistic import FLOOR_MARGIN
from .bounce import ClassicalBounceLaw, MatrixBounceLaw


def available() -> bool:
    """Whether numba can be imported."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def supports(law) -> bool:
    """Whether the kernel implements this bounce law (exact types, not subclasses that may override)."""
    return type(law) in (MatrixBounceLaw, ClassicalBounceLaw)


def _law_arrays(law, zones):
    nz = len(zones.ids)
    if isinstance(law, ClassicalBounceLaw):
        cl = np.array([law.rn_mean, law.rn_sd, law.rt_mean, law.rt_sd, 1.0 if law.rolling_spin else 0.0])
        z = np.zeros
        return (1, cl, np.zeros((1, 1)), np.ones(1, np.int64), z((1, 1), np.int64), np.ones((1, 1), np.int64),
                z((1, 9)), z((1, 9, 9)), z((1, 1, 9)), z((1, 1, 9, 9))), np.zeros(nz, np.int64)
    shapes = list(law.shapes)
    S = len(shapes)
    nmax = max(len(law._shapes[s][0]) for s in shapes)
    nodes_r = np.full((S, nmax), np.inf)
    n_nodes = np.zeros(S, np.int64)
    node_off = np.zeros((S, nmax), np.int64)
    node_cnt = np.ones((S, nmax), np.int64)
    Mm = np.zeros((S, nmax, 9))
    Lm = np.zeros((S, nmax, 9, 9))
    Md, Ld = [], []
    off = 0
    for si, s in enumerate(shapes):
        r, items = law._shapes[s]
        n_nodes[si] = len(r)
        nodes_r[si, :len(r)] = r
        for k, (_, M, L, Mmean, Lmean) in enumerate(items):
            node_off[si, k] = off
            node_cnt[si, k] = len(M)
            off += len(M)
            Md.append(M)
            Ld.append(L)
            Mm[si, k] = Mmean
            Lm[si, k] = Lmean
    zshape = np.array([shapes.index(str(g)) if str(g) in shapes else -1 for g in zones.grain_shape], np.int64)
    return (0, np.zeros(5), nodes_r, n_nodes, node_off, node_cnt, np.ascontiguousarray(np.concatenate(Md)),
            np.ascontiguousarray(np.concatenate(Ld)), Mm, Lm), zshape


def _zone_arrays(zones):
    if zones.raster is None:
        return 0, np.zeros(4), 1, 1, np.full(1, -1, np.int64)
    r = zones.raster
    s = r.spec
    v = r.data.reshape(-1)
    idx = np.full(v.shape, -1, np.int64)
    ok = np.isfinite(v)
    idx[ok] = np.searchsorted(zones.ids, v[ok].astype(np.int64))
    return 1, np.array([s.x0, s.y0, s.dx, s.dy], float), int(s.ncols), int(s.nrows), idx


def _ext_arrays(ext, surf, zones, mu_roll):
    """Per-zone rolling resistance and dissipation, drag constant and forest arrays of the kernel."""
    from .extensions import forest_index
    zmu = np.array([float(check_range(f"zones.soils.{zid}.mu_roll", s.extra.get("mu_roll", mu_roll), 0.0, 10.0))
                    for zid, s in zip(zones.ids, zones.soils)], float)
    zdiss = np.zeros(len(zones.ids))
    drag_c = 0.0
    fidx = np.full(1, -1, np.int64)
    f = np.zeros((4, 0))
    if ext is not None:
        for zd in ext.zone_dissipation:
            if zd.zone not in set(zones.ids.tolist()):
                raise InputError("extensions.zone_dissipation.zone", zd.zone, f"one of the zone ids {list(zones.ids)}")
            zdiss[int(np.searchsorted(zones.ids, zd.zone))] = zd.factor
        if ext.air_drag is not None:
            drag_c = 0.5 * ext.air_drag.air_density * ext.air_drag.drag_coefficient * np.pi
        if ext.forests:
            fidx = forest_index(ext.forests, surf.buckets)
            f = np.array([[fo.stem_density / 1e4, fo.mean_dbh, fo.tree_height, fo.energy_loss]
                          for fo in ext.forests], float).T.copy()
    return zmu, zdiss, (float(drag_c), fidx, f[0].copy(), f[1].copy(), f[2].copy(), f[3].copy())


def pack(surf, zones, law, *, S0, S1, seg_line, deviation, deviation_classes, clamp_deviation, vn_min, stop_energy,
         stop_speed, max_impacts, max_steps, record_paths, rolling, vn_roll, mu_roll, g, n, record_impacts=None,
         extensions=None, energy_cap=True) -> dict:
    """All run-wide kernel inputs as one dict of arrays and scalars (shipped once to Dask workers)."""
    b = surf.buckets
    gp = np.array([b.x0, b.y0, b.dx, b.dy], float)
    ter = (np.ascontiguousarray(surf.table, np.int64), np.ascontiguousarray(surf.plane),
           np.ascontiguousarray(surf.p0), np.ascontiguousarray(surf.minv), np.ascontiguousarray(surf.normals),
           np.ascontiguousarray(surf.neighbours, np.int64), gp, int(b.ncols), int(b.nrows),
           float(surf.z_min - FLOOR_MARGIN))
    zmu, zdiss, ext = _ext_arrays(extensions, surf, zones, mu_roll)
    zon = _zone_arrays(zones) + (int(zones.default_index), np.asarray(zones.mean_radius, float))
    law_arr, zshape = _law_arrays(law, zones)
    zon = zon + (zshape, zmu, zdiss)
    lo = np.array([c[0] for c in deviation_classes], float)
    hi = np.array([c[1] for c in deviation_classes], float)
    p = np.array([c[2] for c in deviation_classes], float)
    cdf = np.cumsum(p / p.sum())
    dev = (bool(deviation), lo, hi, cdf, bool(clamp_deviation))
    lin = (np.ascontiguousarray(S0, float), np.ascontiguousarray(S1, float), np.asarray(seg_line, np.int64))
    prm = (float(vn_min), float(np.inf if stop_energy is None else stop_energy), float(stop_speed), int(max_impacts),
           int(max_steps), int(record_paths), int(n if record_impacts is None else record_impacts),
           rolling == "friction", float(vn_roll), bool(energy_cap), float(g))
    return dict(args=ter + zon + law_arr + dev + lin + ext + prm, nl=int(seg_line.max()) + 1 if len(seg_line) else 0)


log = logging.getLogger(__name__)

#: One compiled parallel call at a time per process: numba's thread pools (workqueue in particular) must not
#: be entered from two threads at once (Dask threads of an in-process cluster); each call is parallel itself.
_KERNEL_LOCK = threading.Lock()


def _call(shared, idx, states, P, V, radius, mass, upar, cap_i, cap_c, cap_p):
    from . import kernel as kn
    m = len(idx)
    nl = shared["nl"]
    o = dict(reason=np.zeros(m, np.int64), stop_pos=np.full((m, 3), np.nan), stop_time=np.full(m, np.nan),
             n_imp=np.zeros(m, np.int64), n_steps=np.zeros(m, np.int64), max_energy=np.zeros(m),
             n_clamped=np.zeros(m, np.int64), n_capped=np.zeros(m, np.int64), err=np.zeros(m, np.int64),
             l_cross=np.zeros((m, nl), bool),
             l_h=np.full((m, nl), np.nan), l_e=np.full((m, nl), np.nan), l_t=np.full((m, nl), np.nan),
             l_xy=np.full((m, nl, 2), np.nan))
    bufs = (np.empty((m, cap_i, kn.N_IMP_COLS)), np.zeros(m, np.int64), np.empty((m, cap_c), np.int64),
            np.empty((m, cap_c)), np.empty((m, cap_c)), np.zeros(m, np.int64),
            np.empty((m, cap_p, kn.N_PATH_COLS)), np.zeros(m, np.int64))
    with _KERNEL_LOCK:
        kn.run_chunk(idx, states, P, V, radius, mass, upar, *shared["args"],
                     o["reason"], o["stop_pos"], o["stop_time"], o["n_imp"], o["n_steps"], o["max_energy"],
                     o["n_clamped"], o["n_capped"], o["err"], o["l_cross"], o["l_h"], o["l_e"], o["l_t"],
                     o["l_xy"], *bufs)
    return o, bufs


def _trim(idx, o, bufs):
    """Per-boulder rows of a finished call: (per-boulder dict, impacts rows, (boulder, cell, E, H), path rows)."""
    imp, imp_n, cbk, cE, cH, cn, pb, pn = bufs
    c = int(cn.max(initial=0))                      # only the used columns of the slots
    cbk, cE, cH = cbk[:, :c], cE[:, :c], cH[:, :c]
    mi = np.arange(imp.shape[1])[None] < imp_n[:, None]
    mc = np.arange(c)[None] < cn[:, None]
    mp = np.arange(pb.shape[1])[None] < pn[:, None]
    return o, imp[mi], (np.repeat(idx, cn), cbk[mc], cE[mc], cH[mc]), pb[mp]


def run_group(shared, idx, states, P, V, radius, mass, upar, caps, workers=None):
    """Simulate the boulders ``idx`` (inputs already sliced to them); overflowing slots are run again larger.

    Deterministic: a boulder's result depends on its own inputs and stream only, so the same call on
    any worker (thread or Dask process) gives the same bytes. Returns ``(parts, used)``: a list of
    ``(positions in idx, _trim(...))`` in increasing boulder order and the slot sizes used.
    """
    if workers is not None:                         # numba's thread count is per calling thread (Dask tasks)
        import numba
        numba.set_num_threads(min(int(workers), numba.config.NUMBA_NUM_THREADS))
    cap_i, cap_c, cap_p = caps
    o, bufs = _call(shared, idx, states, P, V, radius, mass, upar, cap_i, cap_c, cap_p)
    imp_n, cn, pn = bufs[1], bufs[5], bufs[7]
    over = (imp_n > cap_i) | (cn > cap_c) | (pn > cap_p)
    used = (int(imp_n.max(initial=0)), int(cn.max(initial=0)), int(pn.max(initial=0)))
    if not over.any():
        return [(np.arange(len(idx)), _trim(idx, o, bufs))], used
    ok = np.nonzero(~over)[0]
    bad = np.nonzero(over)[0]
    first = _trim(idx[ok], {k: v[ok] for k, v in o.items()}, tuple(x[ok] for x in bufs))
    ci = max(cap_i, int(imp_n.max()) + 1) if cap_i else 0
    cc = max(cap_c, int(cn.max()) + 1)
    cp = max(cap_p, int(pn.max()) + 1) if cap_p else 0
    o2, b2 = _call(shared, idx[bad], states[bad], P[bad], V[bad], radius[bad], mass[bad], upar[bad], ci, cc, cp)
    second = _trim(idx[bad], o2, b2)
    # merge back into boulder order (rows of each part are in boulder order)
    return [(ok, first), (bad, second)], used


def _distributed_client(scheduler):
    """A ``distributed.Client`` from a Client or a scheduler address."""
    try:
        from distributed import Client
    except ImportError:                                                  # pragma: no cover
        raise InputError("scheduler", scheduler, "a Dask scheduler (pip install 'dask[distributed]')") from None
    if isinstance(scheduler, Client):
        return scheduler, False
    if isinstance(scheduler, str):
        try:
            return Client(scheduler, timeout=30), True
        except OSError as exc:
            raise InputError("scheduler", scheduler, f"the address of a running Dask scheduler ({exc})") from None
    raise InputError("scheduler", repr(scheduler), "a distributed.Client or a scheduler address 'tcp://host:port'")


def run(surf, zones, law, pos, vel, radius, mass, params, seed, *, S0, S1, seg_line, nl, deviation,
        deviation_classes, clamp_deviation, vn_min, stop_energy, stop_speed, max_impacts, max_steps, record_paths,
        rolling, record_impacts=None, vn_roll, mu_roll, g, workers=None, chunk_size=1024, progress=None,
        extensions=None, scheduler=None, energy_cap=True):
    """Run the kernel for all boulders; returns a dict of per-boulder arrays and the concatenated rows.

    With ``scheduler`` (a ``distributed.Client`` or an address) the chunks run as Dask tasks, the
    run-wide arrays scattered once; results are assembled in boulder order, so they are the same
    bytes as a local run.
    """
    import numba

    from . import kernel as kn

    n = len(pos)
    if workers is not None:
        check_range("workers", workers, 1, integer=True)
        numba.set_num_threads(min(int(workers), numba.config.NUMBA_NUM_THREADS))
    check_range("chunk_size", chunk_size, 1, integer=True)
    shared = pack(surf, zones, law, S0=S0, S1=S1, seg_line=seg_line, deviation=deviation,
                  deviation_classes=deviation_classes, clamp_deviation=clamp_deviation, vn_min=vn_min,
                  stop_energy=stop_energy, stop_speed=stop_speed, max_impacts=max_impacts, max_steps=max_steps,
                  record_paths=record_paths, rolling=rolling, vn_roll=vn_roll, mu_roll=mu_roll, g=g, n=n,
                  record_impacts=record_impacts, extensions=extensions, energy_cap=energy_cap)
    states_all = kn.boulder_streams(seed, np.arange(n))
    upar = np.asarray(params, float)
    P = np.ascontiguousarray(pos, float)
    V = np.ascontiguousarray(vel, float)
    radius = np.asarray(radius, float)
    mass = np.asarray(mass, float)

    rec_end = min(int(record_paths), n)
    ri = n if record_impacts is None else min(int(record_impacts), n)
    cuts = sorted({0, rec_end, ri, n})
    groups = []
    for a, z in zip(cuts[:-1], cuts[1:]):
        groups += [np.arange(s, min(s + chunk_size, z)) for s in range(a, z, chunk_size)]
    groups = [g_ for g_ in groups if g_.size]
    caps = {"i": 64, "c": 128, "p": 512}

    def caps_for(idx):
        return (caps["i"] if idx[0] < ri else 0, caps["c"], caps["p"] if idx[0] < rec_end else 0)

    results = []
    if scheduler is None:
        for idx in groups:
            parts, used = run_group(shared, idx, states_all[idx], P[idx], V[idx], radius[idx], mass[idx],
                                    upar[idx], caps_for(idx))
            results.append((idx, parts))
            if progress is not None:
                progress(len(idx))
            # slots sized from what the previous chunks needed (speed only: results do not depend on it)
            caps["i"] = max(caps["i"], int(1.2 * used[0]) + 8)
            caps["c"] = max(caps["c"], int(1.2 * used[1]) + 8)
            caps["p"] = max(caps["p"], int(1.2 * used[2]) + 8)
    else:
        client, own = _distributed_client(scheduler)
        try:
            from distributed import as_completed
            log.info("trajectory run: %d boulders in %d chunks on Dask scheduler %s", n, len(groups),
                     getattr(getattr(client, "scheduler", None), "address", client))
            sh = client.scatter(shared, broadcast=True)
            futs = {client.submit(run_group, sh, idx, states_all[idx], P[idx], V[idx], radius[idx], mass[idx],
                                  upar[idx], caps_for(idx), workers, pure=False): k for k, idx in enumerate(groups)}
            done = {}
            for fut in as_completed(list(futs)):
                k = futs[fut]
                done[k] = fut.result()[0]
                if progress is not None:
                    progress(len(groups[k]))
            results = [(groups[k], done[k]) for k in range(len(groups))]
        finally:
            if own:
                client.close()

    out = dict(reason=np.zeros(n, np.int64), stop_pos=np.full((n, 3), np.nan), stop_time=np.full(n, np.nan),
               n_imp=np.zeros(n, np.int64), n_steps=np.zeros(n, np.int64), max_energy=np.zeros(n),
               n_clamped=np.zeros(n, np.int64), n_capped=np.zeros(n, np.int64), err=np.zeros(n, np.int64),
               l_cross=np.zeros((n, nl), bool),
               l_h=np.full((n, nl), np.nan), l_e=np.full((n, nl), np.nan), l_t=np.full((n, nl), np.nan),
               l_xy=np.full((n, nl, 2), np.nan))
    imp_rows, cells, path_rows = [], [], []
    for idx, parts in results:
        for pos_, (o, imp, cell, pth) in parts:
            for key, val in o.items():
                out[key][idx[pos_]] = val
            imp_rows.append(imp)
            cells.append(cell)
            path_rows.append(pth)
    bad = out["err"] > 0
    if bad.any():
        zi = int(out["err"][bad][0]) - 1
        raise InputError("grain shape", str(zones.grain_shape[zi]), f"one of the fitted shapes {law.shapes}")
    law.n_clamped += int(out["n_clamped"].sum())

    # rows in boulder order (stable sort on the boulder column; rows of one boulder keep their order)
    def in_order(key):
        return len(key) < 2 or bool(np.all(key[1:] >= key[:-1]))

    def by_boulder(rows, col, ncols):
        a = np.concatenate(rows) if rows else np.zeros((0, ncols))
        return a if in_order(a[:, col]) else a[np.argsort(a[:, col], kind="stable")]

    imp = by_boulder(imp_rows, 0, kn.N_IMP_COLS)
    if len(imp):
        imp[:, 18] = zones.ids[imp[:, 18].astype(np.int64)]
    cb = np.concatenate([c[0] for c in cells]) if cells else np.zeros(0, np.int64)
    order = slice(None) if in_order(cb) else np.argsort(cb, kind="stable")
    ck = np.concatenate([c[1] for c in cells])[order] if cells else np.zeros(0, np.int64)
    cE = np.concatenate([c[2] for c in cells])[order] if cells else np.zeros(0)
    cH = np.concatenate([c[3] for c in cells])[order] if cells else np.zeros(0)
    ncell = int(surf.buckets.ncols) * int(surf.buckets.nrows)
    out["cell"] = (cb[order].astype(np.int64) * ncell + ck.astype(np.int64), cE, cH)     # boulder-major key
    out["impacts"] = imp
    out["paths"] = by_boulder(path_rows, 0, kn.N_PATH_COLS)
    return out
