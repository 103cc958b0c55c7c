"""Driver of the compiled kernel (:mod:`rockpipe.trajectory.kernel`): packs the inputs into arrays, runs
the boulders in chunks over ``workers`` threads and unpacks the per-boulder slots.

Used by :func:`rockpipe.trajectory.engine.simulate` with ``engine="numba"`` (or ``"auto"`` when numba
is installed and the bounce law is a :class:`MatrixBounceLaw` or :class:`ClassicalBounceLaw`).
"""

from __future__ import annotations

import numpy as np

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


def run(surf, zones, law, pos, vel, radius, mass, params, seed, *, S0, S1, seg_line, nl, deviation,
        deviation_classes, clamp_deviation, vn_min, stop_energy, stop_speed, max_impacts, max_steps, record_paths,
        rolling, record_impacts=None, vn_roll, mu_roll, vn_hop, g, workers=None, chunk_size=1024, progress=None):
    """Run the kernel for all boulders; returns a dict of per-boulder arrays and the concatenated rows."""
    import numba

    from . import kernel as kn

    n = len(pos)
    if workers is not None:
        if workers < 1:
            raise InputError("workers", workers, "an integer >= 1")
        numba.set_num_threads(min(int(workers), numba.config.NUMBA_NUM_THREADS))
    b = surf.buckets
    gp = np.array([b.x0, b.y0, b.dx, b.dy], float)
    ter = (np.ascontiguousarray(surf.table, np.int64), np.ascontiguousarray(surf.plane),
           np.ascontiguousarray(surf.p0), np.ascontiguousarray(surf.minv), np.ascontiguousarray(surf.normals),
           gp, int(b.ncols), int(b.nrows), float(surf.z_min - FLOOR_MARGIN))
    zk = _zone_arrays(zones)
    zon = zk + (int(zones.default_index), np.asarray(zones.mean_radius, float))
    law_arr, zshape = _law_arrays(law, zones)
    lo = np.array([c[0] for c in deviation_classes], float)
    hi = np.array([c[1] for c in deviation_classes], float)
    p = np.array([c[2] for c in deviation_classes], float)
    cdf = np.cumsum(p / p.sum())
    dev = (bool(deviation), lo, hi, cdf, bool(clamp_deviation))
    lin = (np.ascontiguousarray(S0, float), np.ascontiguousarray(S1, float), np.asarray(seg_line, np.int64))
    prm = (float(vn_min), float(np.inf if stop_energy is None else stop_energy), float(stop_speed), int(max_impacts),
           int(max_steps), int(record_paths), int(n if record_impacts is None else record_impacts), rolling == "friction", float(vn_roll), float(mu_roll), float(vn_hop),
           float(g))
    states_all = kn.boulder_streams(seed, np.arange(n))
    upar = np.asarray(params, float)
    P = np.ascontiguousarray(pos, float)
    V = np.ascontiguousarray(vel, float)

    out = dict(reason=np.zeros(n, np.int64), stop_pos=np.full((n, 3), np.nan), stop_time=np.full(n, np.nan),
               n_imp=np.zeros(n, np.int64), max_energy=np.zeros(n), n_clamped=np.zeros(n, np.int64),
               err=np.zeros(n, np.int64), l_cross=np.zeros((n, nl), bool), l_h=np.full((n, nl), np.nan),
               l_e=np.full((n, nl), np.nan), l_t=np.full((n, nl), np.nan))
    imp_parts, cell_parts, path_parts = {}, {}, {}
    caps = {"i": 64, "c": 128, "p": 512}

    def call(idx, cap_i, cap_c, cap_p):
        m = len(idx)
        o = dict(reason=np.zeros(m, np.int64), stop_pos=np.full((m, 3), np.nan), stop_time=np.full(m, np.nan),
                 n_imp=np.zeros(m, np.int64), max_energy=np.zeros(m), n_clamped=np.zeros(m, np.int64),
                 err=np.zeros(m, np.int64), l_cross=np.zeros((m, nl), bool), l_h=np.full((m, nl), np.nan),
                 l_e=np.full((m, nl), np.nan), l_t=np.full((m, nl), np.nan))
        bufs = (np.empty((m, cap_i, kn.N_IMP_COLS)), np.zeros(m, np.int64), np.empty((m, cap_c), np.int64),
                np.empty((m, cap_c)), np.empty((m, cap_c)), np.zeros(m, np.int64),
                np.empty((m, cap_p, kn.N_PATH_COLS)), np.zeros(m, np.int64))
        kn.run_chunk(idx, states_all[idx], P[idx], V[idx], radius[idx], mass[idx], upar[idx], *ter, *zon, zshape,
                     *law_arr, *dev, *lin, *prm,
                     o["reason"], o["stop_pos"], o["stop_time"], o["n_imp"], o["max_energy"], o["n_clamped"],
                     o["err"], o["l_cross"], o["l_h"], o["l_e"], o["l_t"], *bufs)
        return o, bufs

    def store(idx, o, bufs):
        for key, val in o.items():
            out[key][idx] = val
        imp, imp_n, cbk, cE, cH, cn, pb, pn = bufs
        for k, bi in enumerate(idx):
            imp_parts[bi] = imp[k, :imp_n[k]].copy() if imp_n[k] else None
            cell_parts[bi] = (cbk[k, :cn[k]].copy(), cE[k, :cn[k]].copy(), cH[k, :cn[k]].copy())
            if pn[k]:
                path_parts[bi] = pb[k, :pn[k]].copy()

    def store_fast(idx, o, bufs):
        """Vectorised store for a chunk without overflow (rows in boulder order)."""
        for key, val in o.items():
            out[key][idx] = val
        imp, imp_n, cbk, cE, cH, cn, pb, pn = bufs
        mi = np.arange(imp.shape[1])[None] < imp_n[:, None]
        mc = np.arange(cbk.shape[1])[None] < cn[:, None]
        imp_parts[int(idx[0])] = ("chunk", imp[mi], None)
        cell_parts[int(idx[0])] = ("chunk", (np.repeat(idx, cn), cbk[mc], cE[mc], cH[mc]), None)
        if pb.shape[1]:
            mp = np.arange(pb.shape[1])[None] < pn[:, None]
            if mp.any():
                path_parts[int(idx[0])] = pb[mp]

    rec_end = min(int(record_paths), n)
    ri = n if record_impacts is None else min(int(record_impacts), n)
    cuts = sorted({0, rec_end, ri, n})
    groups = []
    for a, z in zip(cuts[:-1], cuts[1:]):
        groups += [np.arange(s, min(s + chunk_size, z)) for s in range(a, z, chunk_size)]
    for idx in groups:
        if idx.size == 0:
            continue
        cap_p = caps["p"] if idx[0] < rec_end else 0
        cap_i = caps["i"] if idx[0] < ri else 0
        o, bufs = call(idx, cap_i, caps["c"], cap_p)
        imp_n, cn, pn = bufs[1], bufs[5], bufs[7]
        over = (imp_n > cap_i) | (cn > caps["c"]) | (pn > cap_p)
        if over.any():
            # keep the others, simulate the overflowing boulders again with larger slots (same streams)
            ok = ~over
            store(idx[ok], {k: v[ok] for k, v in o.items()},
                  tuple(x[ok] for x in bufs))
            ci = max(cap_i, int(imp_n.max()) + 1) if cap_i else 0
            cc = max(caps["c"], int(cn.max()) + 1)
            cp = max(cap_p, int(pn.max()) + 1) if cap_p else 0
            o2, b2 = call(idx[over], ci, cc, cp)
            store(idx[over], o2, b2)
        else:
            store_fast(idx, o, bufs)
        if progress is not None:
            progress(len(idx))
        if cap_i:
            caps["i"] = max(caps["i"], int(1.2 * imp_n.max()) + 8)
        caps["c"] = max(caps["c"], int(1.2 * cn.max()) + 8)
        if cap_p:
            caps["p"] = max(caps["p"], int(1.2 * pn.max()) + 8)
    bad = out["err"] > 0
    if bad.any():
        zi = int(out["err"][bad][0]) - 1
        raise InputError("grain shape", str(zones.grain_shape[zi]), f"one of the fitted shapes {law.shapes}")
    law.n_clamped += int(out["n_clamped"].sum())

    # rows in boulder order
    imp_rows, cell_b, cell_k, cell_E, cell_H, path_rows = [], [], [], [], [], []
    for key in sorted(imp_parts):
        v = imp_parts[key]
        if v is None:
            continue
        imp_rows.append(v[1] if isinstance(v, tuple) else v)
    for key in sorted(cell_parts):
        v = cell_parts[key]
        if isinstance(v, tuple) and len(v) == 3 and isinstance(v[0], str):
            bb, kk, ee, hh = v[1]
        else:
            kk, ee, hh = v
            bb = np.full(len(kk), key, np.int64)
        cell_b.append(bb)
        cell_k.append(kk)
        cell_E.append(ee)
        cell_H.append(hh)
    for key in sorted(path_parts):
        path_rows.append(path_parts[key])
    imp = np.concatenate(imp_rows) if imp_rows else np.zeros((0, kn.N_IMP_COLS))
    if len(imp):
        imp[:, 18] = zones.ids[imp[:, 18].astype(np.int64)]
    cb = np.concatenate(cell_b) if cell_b else np.zeros(0, np.int64)
    ck = np.concatenate(cell_k) if cell_k else np.zeros(0, np.int64)
    out["cell"] = (ck.astype(np.int64) * n + cb.astype(np.int64),
                   np.concatenate(cell_E) if cell_E else np.zeros(0),
                   np.concatenate(cell_H) if cell_H else np.zeros(0))
    out["impacts"] = imp
    out["paths"] = np.concatenate(path_rows) if path_rows else np.zeros((0, kn.N_PATH_COLS))
    return out
