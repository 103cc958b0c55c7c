"""Compiled (numba) trajectory kernel: one boulder per loop iteration, boulders in parallel.

Same physics as the numpy event loop of :mod:`rockpipe.trajectory.engine`
(exact parabola, bucket DDA walk, closed-form parabola/triangle roots,
matrix or classical bounce law, deviation, rolling hops, stopping), written
as one compiled loop per boulder so that no Python runs per event. The
boulders of a chunk are distributed over threads with ``numba.prange``.

Randomness: each boulder has its own xoshiro256** stream whose state is
derived from ``(seed, boulder index)`` only (splitmix64 of a SeedSequence
key and the index), so results do not depend on the number of threads, the
chunking or the number of boulders simulated alongside.

Variable-length outputs (impacts, per-cell segments, path samples) go to
per-boulder slots of fixed capacity; a boulder that overflows its slot is
simply simulated again with a larger slot (same stream, same result).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

T_TOL = 1e-9
BARY_TOL = 1e-9
LIFT = 1e-6
N_IMP_COLS = 23
N_PATH_COLS = 9

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


# ----------------------------------------------------------------------------------------------- RNG
@njit(cache=True)
def _splitmix(x):
    x = x + np.uint64(0x9E3779B97F4A7C15)
    z = x
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x, z ^ (z >> np.uint64(31))


@njit(cache=True)
def _seed_states(key0, key1, index):
    out = np.empty((len(index), 4), np.uint64)
    for k in range(len(index)):
        x = key0 ^ (np.uint64(index[k]) * np.uint64(0xD1B54A32D192ED03) + key1)
        for w in range(4):
            x, z = _splitmix(x)
            out[k, w] = z
    return out


def boulder_streams(seed: int, index) -> np.ndarray:
    """xoshiro256** states (len(index), 4) of the boulders ``index`` for ``seed`` (depends on nothing else)."""
    key = np.random.SeedSequence(int(seed)).generate_state(2, np.uint64)
    return _seed_states(key[0], key[1], np.asarray(index, np.int64))


@njit(cache=True, inline="always")
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@njit(cache=True)
def _next(s):
    r = _rotl(s[1] * np.uint64(5), 7) * np.uint64(9)
    t = s[1] << np.uint64(17)
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = _rotl(s[3], 45)
    return r


@njit(cache=True)
def _uniform(s):
    return float(_next(s) >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _normal(s):
    u1 = 1.0 - _uniform(s)
    u2 = _uniform(s)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


# ------------------------------------------------------------------------------------------- geometry
@njit(cache=True, inline="always")
def _root(B, C, g):
    D = B * B + 2.0 * g * C
    if D < 0:
        return np.nan
    s = math.sqrt(D)
    if B >= 0:
        return (B + s) / g
    den = s - B
    return 2.0 * C / den if den != 0 else np.nan


@njit(cache=True, inline="always")
def _inside(tp0, minv, tri, x, y):
    q0 = x - tp0[tri, 0]
    q1 = y - tp0[tri, 1]
    l1 = minv[tri, 0, 0] * q0 + minv[tri, 0, 1] * q1
    l2 = minv[tri, 1, 0] * q0 + minv[tri, 1, 1] * q1
    return (l1 >= -BARY_TOL) and (l2 >= -BARY_TOL) and (l1 + l2 <= 1 + BARY_TOL)


@njit(cache=True)
def _height_bucket(table, plane, tp0, minv, bk, x, y):
    for k in range(table.shape[1]):
        tri = table[bk, k]
        if tri >= 0 and _inside(tp0, minv, tri, x, y):
            return plane[tri, 0] * x + plane[tri, 1] * y + plane[tri, 2]
    return np.nan


@njit(cache=True)
def _height(table, plane, tp0, minv, gp, ncols, nrows, x, y):
    i = int(math.floor((x - gp[0]) / gp[2]))
    j = int(math.floor((y - gp[1]) / gp[3]))
    if i < 0 or i >= ncols or j < 0 or j >= nrows:
        return np.nan
    return _height_bucket(table, plane, tp0, minv, j * ncols + i, x, y)


@njit(cache=True)
def _steepest(n, out):
    dx, dy, dz = n[2] * n[0], n[2] * n[1], -1.0 + n[2] * n[2]
    nn = math.sqrt(dx * dx + dy * dy + dz * dz)
    if nn > 1e-9:
        out[0], out[1], out[2] = dx / nn, dy / nn, dz / nn
        return True
    out[0] = out[1] = out[2] = 0.0
    return False


@njit(cache=True, inline="always")
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


# ------------------------------------------------------------------------------------- one boulder
@njit(cache=True)
def _one(k, b, s, P, V, radius, mass, u_par,
         table, plane, tp0, minv, normals, gp, ncols, nrows, z_floor,
         zkind, zgp, zncols, znrows, zidx, zdefault, zR, zshape,
         law_kind, cl, nodes_r, n_nodes, node_off, node_cnt, Mdraw, Ldraw, Mmean, Lmean,
         deviation, dev_lo, dev_hi, dev_cdf, clamp,
         S0, S1, seg_line,
         vn_min, stop_energy, stop_speed, max_impacts, max_steps, record_paths, record_impacts, friction, vn_roll, mu_roll, vn_hop, g,
         reason, stop_pos, stop_time, n_imp, max_energy, n_clamped, err,
         l_cross, l_h, l_e, l_t,
         imp_buf, imp_n, cell_bk, cell_E, cell_H, cell_n, path_buf, path_n):
    cap_i = imp_buf.shape[1]
    cap_c = cell_bk.shape[1]
    cap_p = path_buf.shape[1]
    K = table.shape[1]
    p0 = P[k].copy()
    v0 = V[k].copy()
    R = radius[k]
    m = mass[k]
    inertia = 0.4 * m * R * R
    om = np.zeros(3)
    t0 = 0.0
    rec = b < record_paths
    nI = 0
    nC = 0
    nP = 0
    nimp = 0
    steps = 0
    emax = 0.5 * m * (v0[0] ** 2 + v0[1] ** 2 + v0[2] ** 2)
    ncl = 0
    nrm = np.empty(3)
    tdir = np.empty(3)
    wv = np.empty(3)
    dsd = np.empty(3)
    nxt = np.empty(3)
    tre = np.empty(3)
    vre = np.empty(3)
    omre = np.empty(3)
    vi = np.empty(3)
    Vin = np.empty(3)
    Vre = np.empty(3)
    A = np.empty(9)
    z9 = np.empty(9)
    ns = S0.shape[0]
    # start
    i = int(math.floor((p0[0] - gp[0]) / gp[2]))
    j = int(math.floor((p0[1] - gp[1]) / gp[3]))
    if i < 0 or i >= ncols or j < 0 or j >= nrows or not np.isfinite(p0[2]):
        reason[k] = 4
        stop_pos[k, :] = p0
        stop_time[k] = 0.0
        max_energy[k] = emax
        return
    if rec:
        if nP < cap_p:
            path_buf[k, nP, 0] = b
            path_buf[k, nP, 1] = t0
            path_buf[k, nP, 2:5] = p0
            path_buf[k, nP, 5:8] = v0
            path_buf[k, nP, 8] = 0.0
        nP += 1
    ta = 0.0
    tf = _root(v0[2], p0[2] - z_floor, g)
    if not np.isfinite(tf):
        tf = 0.0
    code = 0
    T_end = 0.0
    while True:
        steps += 1
        vx, vy, vz = v0[0], v0[1], v0[2]
        if vx > 0:
            tx = (gp[0] + (i + 1) * gp[2] - p0[0]) / vx
        elif vx < 0:
            tx = (gp[0] + i * gp[2] - p0[0]) / vx
        else:
            tx = np.inf
        if vy > 0:
            ty = (gp[1] + (j + 1) * gp[3] - p0[1]) / vy
        elif vy < 0:
            ty = (gp[1] + j * gp[3] - p0[1]) / vy
        else:
            ty = np.inf
        tb = min(min(tx, ty), tf)
        bk = j * ncols + i
        t_hit = np.inf
        tri_hit = -1
        for kk in range(K):
            tri = table[bk, kk]
            if tri < 0:
                continue
            a_, b_, c_ = plane[tri, 0], plane[tri, 1], plane[tri, 2]
            t = _root(vz - a_ * vx - b_ * vy, p0[2] - a_ * p0[0] - b_ * p0[1] - c_, g)
            if t >= ta - T_TOL and t <= tb + T_TOL and t >= 0 and t < t_hit:
                if _inside(tp0, minv, tri, p0[0] + vx * t, p0[1] + vy * t):
                    t_hit = t
                    tri_hit = tri
        hit = tri_hit >= 0
        te = min(tb, t_hit)
        # per-cell maxima on [ta, te]
        te_f = te if np.isfinite(te) else ta
        vza = vz - g * ta
        vzb = vz - g * te_f
        h2 = vx * vx + vy * vy
        E_seg = 0.5 * m * max(h2 + vza * vza, h2 + vzb * vzb)
        H_seg = -np.inf
        for q in range(K + 2):
            if q == 0:
                tq = ta
            elif q == 1:
                tq = te_f
            else:
                tri = table[bk, q - 2]
                if tri >= 0:
                    tap = (vz - plane[tri, 0] * vx - plane[tri, 1] * vy) / g
                else:
                    tap = vz / g
                if not (tap > ta and tap < te_f):
                    continue                      # clipped to an end point: already evaluated
                tq = tap
            xq = p0[0] + vx * tq
            yq = p0[1] + vy * tq
            zq = p0[2] + vz * tq - 0.5 * g * tq * tq
            hz = _height_bucket(table, plane, tp0, minv, bk, xq, yq)
            if not np.isfinite(hz):
                hz = _height(table, plane, tp0, minv, gp, ncols, nrows, xq, yq)
            if np.isfinite(hz) and zq - hz > H_seg:
                H_seg = zq - hz
        if not np.isfinite(H_seg):
            H_seg = np.nan
        if nC > 0 and nC <= cap_c and cell_bk[k, nC - 1] == bk:
            if E_seg > cell_E[k, nC - 1]:
                cell_E[k, nC - 1] = E_seg
            if not np.isnan(H_seg) and not (H_seg <= cell_H[k, nC - 1]):
                cell_H[k, nC - 1] = H_seg
        else:
            if nC < cap_c:
                cell_bk[k, nC] = bk
                cell_E[k, nC] = E_seg
                cell_H[k, nC] = H_seg
            nC += 1
        if E_seg > emax:
            emax = E_seg
        if rec and ta > 0:
            if nP < cap_p:
                path_buf[k, nP, 0] = b
                path_buf[k, nP, 1] = t0 + ta
                path_buf[k, nP, 2] = p0[0] + vx * ta
                path_buf[k, nP, 3] = p0[1] + vy * ta
                path_buf[k, nP, 4] = p0[2] + vz * ta - 0.5 * g * ta * ta
                path_buf[k, nP, 5] = vx
                path_buf[k, nP, 6] = vy
                path_buf[k, nP, 7] = vza
                path_buf[k, nP, 8] = 0.0
            nP += 1
        # advance the walk when there is no impact
        left = False
        if not hit:
            if tf <= min(tx, ty):
                left = True
            elif tx <= ty:
                i += 1 if vx > 0 else (-1 if vx < 0 else 0)
                ta = tx
            else:
                j += 1 if vy > 0 else (-1 if vy < 0 else 0)
                ta = ty
            if i < 0 or i >= ncols or j < 0 or j >= nrows:
                left = True
        if left or hit:
            T = t_hit if hit else (te if np.isfinite(te) else ta)
            # evaluation-line crossings of the flight over [0, T]
            if ns:
                ax, ay = p0[0], p0[1]
                dx, dy = vx * T, vy * T
                for si in range(ns):
                    ex, ey = S1[si, 0] - S0[si, 0], S1[si, 1] - S0[si, 1]
                    den = dx * ey - dy * ex
                    if den == 0:
                        continue
                    wx, wy = S0[si, 0] - ax, S0[si, 1] - ay
                    sv = (wx * ey - wy * ex) / den
                    uv = (wx * dy - wy * dx) / den
                    if sv >= 0 and sv <= 1 and uv >= 0 and uv <= 1:
                        tc = sv * T
                        xc, yc = ax + vx * tc, ay + vy * tc
                        zc = p0[2] + vz * tc - 0.5 * g * tc * tc
                        vzc = vz - g * tc
                        Hc = zc - _height(table, plane, tp0, minv, gp, ncols, nrows, xc, yc)
                        Ec = 0.5 * m * (h2 + vzc * vzc)
                        li = seg_line[si]
                        l_cross[k, li] = True
                        if not np.isnan(Hc) and (np.isnan(l_h[k, li]) or Hc > l_h[k, li]):
                            l_h[k, li] = Hc
                        if np.isnan(l_e[k, li]) or Ec > l_e[k, li]:
                            l_e[k, li] = Ec
                        if np.isnan(l_t[k, li]) or t0 + tc < l_t[k, li]:
                            l_t[k, li] = t0 + tc
        if left:
            code = 2
            T_end = T
            break
        if hit:
            th = t_hit
            pix = p0[0] + vx * th
            piy = p0[1] + vy * th
            piz = p0[2] + vz * th - 0.5 * g * th * th
            vi[0], vi[1], vi[2] = vx, vy, vz - g * th
            for q in range(3):
                nrm[q] = normals[tri_hit, q]
            # zone
            zi = zdefault
            if zkind == 1:
                ii = int(math.floor((pix - zgp[0]) / zgp[2]))
                jj = int(math.floor((piy - zgp[1]) / zgp[3]))
                if ii >= 0 and ii < zncols and jj >= 0 and jj < znrows:
                    zz = zidx[jj * zncols + ii]
                    if zz >= 0:
                        zi = zz
            rb_rm = R / zR[zi]
            # operator A
            if law_kind == 0:
                sh = zshape[zi]
                if sh < 0:
                    err[k] = 1 + zi
                    code = 3
                    T_end = 0.0
                    break
                for q in range(9):
                    z9[q] = _normal(s)
                nn_ = n_nodes[sh]
                rs = rb_rm
                if rs < nodes_r[sh, 0] or rs > nodes_r[sh, nn_ - 1]:
                    ncl += 1
                    rs = min(max(rs, nodes_r[sh, 0]), nodes_r[sh, nn_ - 1])
                if nn_ == 1:
                    kn, w = 0, 0.0
                else:
                    kn = 0
                    while kn + 1 < nn_ - 1 and nodes_r[sh, kn + 1] <= rs:
                        kn += 1
                    w = (rs - nodes_r[sh, kn]) / (nodes_r[sh, kn + 1] - nodes_r[sh, kn])
                up = u_par[k]
                for q in range(9):
                    A[q] = 0.0
                for side in range(2 if nn_ > 1 else 1):
                    node = kn + side
                    ws = (1.0 - w) if side == 0 else w
                    if np.isnan(up):
                        for r_ in range(9):
                            acc = Mmean[sh, node, r_]
                            for c_ in range(9):
                                acc += Lmean[sh, node, r_, c_] * z9[c_]
                            A[r_] += ws * acc
                    else:
                        cnt = node_cnt[sh, node]
                        d = min(int(up * cnt), cnt - 1) + node_off[sh, node]
                        for r_ in range(9):
                            acc = Mdraw[d, r_]
                            for c_ in range(9):
                                acc += Ldraw[d, r_, c_] * z9[c_]
                            A[r_] += ws * acc
            else:
                rt = min(max(cl[2] + cl[3] * _normal(s), 0.0), 1.0)
                rn = min(max(cl[0] + cl[1] * _normal(s), 0.0), 1.0)
                for q in range(9):
                    A[q] = 0.0
                A[0] = rt
                A[4] = -rn
                if cl[4] > 0:
                    A[6] = -rt
            delta = 0.0
            if deviation:
                uc = _uniform(s)
                kc = 0
                while kc < len(dev_cdf) - 1 and uc >= dev_cdf[kc]:
                    kc += 1
                delta = dev_lo[kc] + (dev_hi[kc] - dev_lo[kc]) * _uniform(s)
            # incident frame
            vn = _dot(vi, nrm)
            for q in range(3):
                tdir[q] = vi[q] - vn * nrm[q]
            vt = math.sqrt(_dot(tdir, tdir))
            if vt < 1e-12:
                if not _steepest(nrm, tdir):
                    tdir[0], tdir[1], tdir[2] = 1.0 - nrm[0] * nrm[0], -nrm[0] * nrm[1], -nrm[0] * nrm[2]
                    tn = math.sqrt(_dot(tdir, tdir))
                    for q in range(3):
                        tdir[q] /= tn
                vt = 0.0
            else:
                for q in range(3):
                    tdir[q] /= vt
            _cross(tdir, nrm, wv)
            Vin[0], Vin[1], Vin[2] = vt, vn, R * _dot(om, wv)
            for r_ in range(3):
                Vre[r_] = A[3 * r_] * Vin[0] + A[3 * r_ + 1] * Vin[1] + A[3 * r_ + 2] * Vin[2]
            rolled = Vre[1] < vn_min
            if vn_min > 0 and rolled:
                s2 = Vre[0] ** 2 + Vre[1] ** 2
                vn_new = min(vn_min, math.sqrt(s2))
                scale = math.sqrt(max(s2 - vn_new ** 2, 0.0)) / max(abs(Vre[0]), 1e-300)
                Vre[0] *= scale if abs(Vre[0]) > 0 else 0.0
                Vre[1] = vn_new
            # deviation of the reflected plane
            if delta != 0.0:
                flat = not _steepest(nrm, dsd)
                _cross(nrm, tdir, nxt)
                sense = np.sign(_dot(nxt, dsd))
                if sense == 0:
                    sense = 1.0
                dl = math.radians(delta)
                if clamp and not flat:
                    ang = math.acos(min(max(_dot(tdir, dsd), -1.0), 1.0))
                    dl = min(dl, ang)
                if flat:
                    dl *= -1.0 if _uniform(s) < 0.5 else 1.0
                else:
                    dl *= sense
                cd, sd_ = math.cos(dl), math.sin(dl)
                for q in range(3):
                    tre[q] = cd * tdir[q] + sd_ * nxt[q]
            else:
                for q in range(3):
                    tre[q] = tdir[q]
            _cross(tre, nrm, wv)
            for q in range(3):
                vre[q] = Vre[0] * tre[q] + Vre[1] * nrm[q]
                omre[q] = (Vre[2] / R) * wv[q]
            if friction and abs(Vin[1]) < vn_roll:
                vt_new = max(vt - mu_roll * g * nrm[2] * th, 0.0)
                _cross(tdir, nrm, wv)
                for q in range(3):
                    vre[q] = vt_new * tdir[q] + vn_hop * nrm[q]
                    omre[q] = (-vt_new / R) * wv[q]
                Vre[0], Vre[1], Vre[2] = vt_new, vn_hop, -vt_new
                delta = 0.0
                rolled = True
                e_in = 0.5 * m * _dot(vi, vi) + 0.5 * inertia * _dot(om, om)
                e_out = 0.5 * m * _dot(vre, vre) + 0.5 * inertia * _dot(omre, omre)
                f = math.sqrt(min(1.0, e_in / max(e_out, 1e-300)))
                for q in range(3):
                    vre[q] *= f
                    omre[q] *= f
                    Vre[q] *= f
            E_in = 0.5 * m * _dot(vi, vi) + 0.5 * inertia * _dot(om, om)
            E_out = 0.5 * m * _dot(vre, vre) + 0.5 * inertia * _dot(omre, omre)
            nimp += 1
            if b < record_impacts:
                if nI < cap_i:
                    row = imp_buf[k, nI]
                    row[0] = b
                    row[1] = t0 + th
                    row[2], row[3], row[4] = pix, piy, piz
                    row[5:8] = vi
                    row[8:11] = vre
                    row[11:14] = Vin
                    row[14:17] = Vre
                    row[17] = rb_rm
                    row[18] = zi
                    row[19] = delta
                    row[20] = 1.0 if rolled else 0.0
                    row[21] = E_in
                    row[22] = E_out
                nI += 1
            t0 += th
            p0[0], p0[1], p0[2] = pix, piy, piz + LIFT
            for q in range(3):
                v0[q] = vre[q]
                om[q] = omre[q]
            thr = stop_energy if np.isfinite(stop_energy) else 0.5 * m * stop_speed ** 2
            E_chk = E_out
            if rolled and friction:
                E_chk -= 0.5 * m * _dot(vre, nrm) ** 2
            if E_chk < thr:
                code = 1
                T_end = 0.0
                break
            i = int(math.floor((p0[0] - gp[0]) / gp[2]))
            j = int(math.floor((p0[1] - gp[1]) / gp[3]))
            ta = 0.0
            tf = _root(v0[2], p0[2] - z_floor, g)
            if not np.isfinite(tf):
                tf = 0.0
            if rec:
                if nP < cap_p:
                    path_buf[k, nP, 0] = b
                    path_buf[k, nP, 1] = t0
                    path_buf[k, nP, 2:5] = p0
                    path_buf[k, nP, 5:8] = v0
                    path_buf[k, nP, 8] = 1.0
                nP += 1
        if nimp >= max_impacts or steps >= max_steps:
            code = 3
            T_end = 0.0
            break
    # finish
    reason[k] = code
    T = T_end
    stop_pos[k, 0] = p0[0] + v0[0] * T
    stop_pos[k, 1] = p0[1] + v0[1] * T
    stop_pos[k, 2] = p0[2] + v0[2] * T - 0.5 * g * T * T
    stop_time[k] = t0 + T
    if rec:
        if nP < cap_p:
            path_buf[k, nP, 0] = b
            path_buf[k, nP, 1] = t0 + T
            path_buf[k, nP, 2:5] = stop_pos[k]
            path_buf[k, nP, 5] = v0[0]
            path_buf[k, nP, 6] = v0[1]
            path_buf[k, nP, 7] = v0[2] - g * T
            path_buf[k, nP, 8] = 2.0
        nP += 1
    n_imp[k] = nimp
    max_energy[k] = emax
    n_clamped[k] = ncl
    imp_n[k] = nI
    cell_n[k] = nC
    path_n[k] = nP


@njit(cache=True, parallel=True)
def run_chunk(bidx, states, P, V, radius, mass, u_par,
              table, plane, tp0, minv, normals, gp, ncols, nrows, z_floor,
              zkind, zgp, zncols, znrows, zidx, zdefault, zR, zshape,
              law_kind, cl, nodes_r, n_nodes, node_off, node_cnt, Mdraw, Ldraw, Mmean, Lmean,
              deviation, dev_lo, dev_hi, dev_cdf, clamp,
              S0, S1, seg_line,
              vn_min, stop_energy, stop_speed, max_impacts, max_steps, record_paths, record_impacts, friction, vn_roll, mu_roll,
              vn_hop, g,
              reason, stop_pos, stop_time, n_imp, max_energy, n_clamped, err,
              l_cross, l_h, l_e, l_t,
              imp_buf, imp_n, cell_bk, cell_E, cell_H, cell_n, path_buf, path_n):
    """Simulate the boulders ``bidx`` (outputs indexed by position in ``bidx``)."""
    for k in prange(len(bidx)):
        s = states[k].copy()
        _one(k, bidx[k], s, P, V, radius, mass, u_par,
             table, plane, tp0, minv, normals, gp, ncols, nrows, z_floor,
             zkind, zgp, zncols, znrows, zidx, zdefault, zR, zshape,
             law_kind, cl, nodes_r, n_nodes, node_off, node_cnt, Mdraw, Ldraw, Mmean, Lmean,
             deviation, dev_lo, dev_hi, dev_cdf, clamp,
             S0, S1, seg_line,
             vn_min, stop_energy, stop_speed, max_impacts, max_steps, record_paths, record_impacts, friction, vn_roll, mu_roll,
             vn_hop, g,
             reason, stop_pos, stop_time, n_imp, max_energy, n_clamped, err,
             l_cross, l_h, l_e, l_t,
             imp_buf, imp_n, cell_bk, cell_E, cell_H, cell_n, path_buf, path_n)
