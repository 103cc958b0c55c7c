"""Compiled (numba) trajectory kernel: one boulder per loop iteration, boulders in parallel.

Same physics as the numpy event loop of :mod:`rockpipe.trajectory.engine`
(exact parabola, bucket DDA walk, closed-form parabola/triangle roots,
matrix or classical bounce law, deviation, rolling phase, stopping), written
as one compiled loop per boulder so that no Python runs per event. The
boulders of a chunk are distributed over threads with ``numba.prange``.

Randomness: each boulder has its own xoshiro256** stream whose state is
derived from ``(seed, boulder index)`` only (splitmix64 of a SeedSequence
key and the index), so results do not depend on the number of threads, the
chunking or the number of boulders simulated alongside.

Rolling (:func:`roll`): a contact whose incident normal speed is below
``vn_roll`` starts a rolling phase on the triangle hit: constant
acceleration ``5/7 (g_t - mu_roll g n_z u)`` on each plane facet (``g_t``
the in-plane gravity, ``u`` the direction of motion at the start of the
step; Kirkby & Statham's rolling sphere), walked step by step to the next
triangle edge or cell boundary (closed-form quadratic exit times). It ends
by taking off (the next facet falls away faster than the parabola the
boulder would start: its hop ``2 v.n / (g n_z)`` outlasts the crossing of
that facet; a concave contact harder than ``vn_roll``; the surface ends), by stopping
(zero speed on a facet where friction holds) or by leaving the grid.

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


@njit(cache=True)
def _normals(s, out):
    """Fill ``out`` with standard normals, both Box-Muller outputs used (half the logs of :func:`_normal`)."""
    nq = out.shape[0]
    q = 0
    while q < nq:
        r = math.sqrt(-2.0 * math.log(1.0 - _uniform(s)))
        ang = 2.0 * math.pi * _uniform(s)
        out[q] = r * math.cos(ang)
        if q + 1 < nq:
            out[q + 1] = r * math.sin(ang)
        q += 2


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


@njit(cache=True, inline="always")
def _cell_index(x, y, gp):
    """Column and row of the cell holding ``(x, y)`` [m] on the grid ``gp = (x0, y0, dx, dy)`` (may be outside)."""
    return int(math.floor((x - gp[0]) / gp[2])), int(math.floor((y - gp[1]) / gp[3]))


@njit(cache=True, inline="always")
def _clamp_cell(i, j, ncols, nrows):
    """``(i, j)`` moved onto the grid: a point on its border (rounding, or a lift of 1e-6 m) stays in."""
    return min(max(i, 0), ncols - 1), min(max(j, 0), nrows - 1)


@njit(cache=True)
def _height(table, plane, tp0, minv, gp, ncols, nrows, x, y):
    i, j = _cell_index(x, y, gp)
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



@njit(cache=True, inline="always")
def _exit_time(c0, c1, c2):
    """First t >= 0 at which ``c0 + c1 t + c2 t^2 / 2`` (>= 0 now) crosses to negative; inf if never [s]."""
    if c1 >= 0 and c2 >= 0:
        return np.inf                               # non-decreasing for t >= 0: never crosses (no sqrt)
    if abs(c2) < 1e-14:
        if c1 < 0:
            return max(-c0 / c1, 0.0)
        return np.inf
    D = c1 * c1 - 2.0 * c2 * c0
    if D < 0:
        return np.inf
    sq = math.sqrt(D)
    # roots of (c2/2) t^2 + c1 t + c0, numerically stable
    qq = -(c1 + (sq if c1 >= 0 else -sq))
    r1 = qq / c2
    r2 = (2.0 * c0 / qq) if qq != 0 else r1
    lo, hi = (r1, r2) if r1 <= r2 else (r2, r1)
    if lo >= -1e-12 and c1 + c2 * lo < 0:
        return max(lo, 0.0)
    if hi >= -1e-12 and c1 + c2 * hi < 0:
        return max(hi, 0.0)
    return np.inf


@njit(cache=True, inline="always")
def _cell_record(k, bk, E, H, cell_bk, cell_E, cell_H, nC):
    """Merge ``(E, H)`` into the boulder's last cell row when it is the same cell, else append; new count."""
    cap_c = cell_bk.shape[1]
    if nC > 0 and nC <= cap_c and cell_bk[k, nC - 1] == bk:
        if E > cell_E[k, nC - 1]:
            cell_E[k, nC - 1] = E
        if not np.isnan(H) and not (H <= cell_H[k, nC - 1]):
            cell_H[k, nC - 1] = H
        return nC
    if nC < cap_c:
        cell_bk[k, nC] = bk
        cell_E[k, nC] = E
        cell_H[k, nC] = H
    return nC + 1


@njit(cache=True, inline="always")
def _zone_at(x, y, zkind, zgp, zncols, znrows, zidx, zdefault):
    zi = zdefault
    if zkind == 1:
        ii, jj = _cell_index(x, y, zgp)
        if ii >= 0 and ii < zncols and jj >= 0 and jj < znrows:
            zz = zidx[jj * zncols + ii]
            if zz >= 0:
                zi = zz
    return zi


@njit(cache=True)
def _path_row(k, nP, path_buf, b, t, p, v, kind):
    if nP < path_buf.shape[1]:
        path_buf[k, nP, 0] = b
        path_buf[k, nP, 1] = t
        path_buf[k, nP, 2] = p[0]
        path_buf[k, nP, 3] = p[1]
        path_buf[k, nP, 4] = p[2]
        path_buf[k, nP, 5] = v[0]
        path_buf[k, nP, 6] = v[1]
        path_buf[k, nP, 7] = v[2]
        path_buf[k, nP, 8] = kind
    return nP + 1


@njit(cache=True, inline="always")
def _line_record(k, li, H, E, t, xc, yc, l_cross, l_h, l_e, l_t, l_xy):
    """Merge one crossing of evaluation line ``li`` into boulder slot ``k``'s maxima.

    Passing height ``H`` [m] (NaN: no terrain below, not counted), energy ``E`` [J], time ``t`` [s] and
    crossing point ``xc, yc`` [m]: H^max and Ec^max are kept, the first time is the smallest and the
    point is the first crossing's; the flight and the rolling phase share it.
    """
    l_cross[k, li] = True
    if not np.isnan(H) and (np.isnan(l_h[k, li]) or H > l_h[k, li]):
        l_h[k, li] = H
    if np.isnan(l_e[k, li]) or E > l_e[k, li]:
        l_e[k, li] = E
    if np.isnan(l_t[k, li]) or t < l_t[k, li]:
        l_t[k, li] = t
        l_xy[k, li, 0] = xc
        l_xy[k, li, 1] = yc


@njit(cache=True, inline="always")
def _floor_time(vz, z, z_floor, g):
    """Time [s] for a flight from height ``z`` [m] with vertical speed ``vz`` [m/s] to reach ``z_floor``; 0 if never.

    The floor lies below the whole terrain: reaching it ends the walk (the boulder left the terrain).
    """
    tf = _root(vz, z - z_floor, g)
    return tf if np.isfinite(tf) else 0.0


#: Translational share of the acceleration of a rolling solid sphere, 1 / (1 + I / (m R^2)) [-].
ROLL_FACTOR = 5.0 / 7.0
#: Codes returned by :func:`roll`.
ROLL_TAKEOFF, ROLL_STOPPED, ROLL_LEFT, ROLL_LIMIT = 0, 1, 2, 3


@njit(cache=True)
def roll(k, b, s, p, v, om, tri, st, R, m,
         table, plane, tp0, minv, normals, nbr, gp, ncols, nrows,
         zkind, zgp, zncols, znrows, zidx, zdefault, zmu, zdiss,
         fidx, f_rate, f_dbh, f_ht, f_loss, tau,
         S0, S1, seg_line, vn_min, vn_roll, max_steps, rec, g,
         cnt, l_cross, l_h, l_e, l_t, l_xy, cell_bk, cell_E, cell_H, path_buf):
    """Rolling phase of boulder slot ``k`` from ``p`` (on triangle ``tri``) with velocity ``v`` (in its plane).

    Per step (one facet and one cell at a time): acceleration
    ``a = 5/7 (g_t - mu g n_z u)`` [m/s^2] (``g_t`` gravity in the plane,
    ``u`` the unit direction of motion at the start of the step, ``mu``
    the zone's rolling resistance), constant over the step; the step ends
    at the first of: a triangle edge, a cell boundary, the along-track
    speed reaching zero. ``p``, ``v``, ``om`` (spin of rolling without
    slip), ``st[0]`` (time [s]), ``cnt`` (cells, path rows, steps) and
    ``tau[0]`` (forest optical depth left) are updated in place.

    Returns
    -------
    int
        ``ROLL_TAKEOFF`` (fly from ``p`` with ``v``), ``ROLL_STOPPED``,
        ``ROLL_LEFT`` (left the grid), ``ROLL_LIMIT`` (``max_steps``).
    """
    i, j = _cell_index(p[0], p[1], gp)
    i, j = _clamp_cell(i, j, ncols, nrows)
    ns = S0.shape[0]
    has_forest = f_rate.shape[0] > 0
    tx_turn = np.nan
    ty_turn = np.nan
    crossed = False                                 # a triangle edge was crossed since the last turning point
    a = np.empty(3)
    u = np.empty(3)
    # the step's exit conditions, each a quadratic c0 + c1 t + c2 t^2 / 2 that stays >= 0 until the boulder
    # leaves (columns c0, c1, c2); row e is event e + 1: barycentric l1, l2, l0 (triangle edges), then the
    # cell's sides x+, x-, y+, y-
    exits = np.empty((7, 3))
    code = ROLL_STOPPED
    while True:
        cnt[2] += 1
        if cnt[2] >= max_steps:
            code = ROLL_LIMIT
            break
        n0, n1, n2 = normals[tri, 0], normals[tri, 1], normals[tri, 2]
        # keep the state on the facet (rounding)
        vn_ = v[0] * n0 + v[1] * n1 + v[2] * n2
        v[0] -= vn_ * n0
        v[1] -= vn_ * n1
        v[2] -= vn_ * n2
        p[2] = plane[tri, 0] * p[0] + plane[tri, 1] * p[1] + plane[tri, 2]
        gtx, gty, gtz = g * n2 * n0, g * n2 * n1, g * (n2 * n2 - 1.0)
        gtn = math.sqrt(gtx * gtx + gty * gty + gtz * gtz)
        zi = _zone_at(p[0], p[1], zkind, zgp, zncols, znrows, zidx, zdefault)
        fr = zmu[zi] * g * n2
        sp = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if sp < 1e-9:
            if gtn <= fr or gtn < 1e-12:
                code = ROLL_STOPPED
                break
            u[0], u[1], u[2] = gtx / gtn, gty / gtn, gtz / gtn
            sp = 0.0
            v[0] = v[1] = v[2] = 0.0
        else:
            u[0], u[1], u[2] = v[0] / sp, v[1] / sp, v[2] / sp
        a[0] = ROLL_FACTOR * (gtx - fr * u[0])
        a[1] = ROLL_FACTOR * (gty - fr * u[1])
        a[2] = ROLL_FACTOR * (gtz - fr * u[2])
        adot = a[0] * u[0] + a[1] * u[1] + a[2] * u[2]
        t_zero = sp / (-adot) if (adot < 0 and sp > 0) else np.inf
        # triangle edges: barycentric coordinates are quadratics in t
        q0 = p[0] - tp0[tri, 0]
        q1 = p[1] - tp0[tri, 1]
        l1 = minv[tri, 0, 0] * q0 + minv[tri, 0, 1] * q1
        d1 = minv[tri, 0, 0] * v[0] + minv[tri, 0, 1] * v[1]
        e1 = minv[tri, 0, 0] * a[0] + minv[tri, 0, 1] * a[1]
        l2 = minv[tri, 1, 0] * q0 + minv[tri, 1, 1] * q1
        d2 = minv[tri, 1, 0] * v[0] + minv[tri, 1, 1] * v[1]
        e2 = minv[tri, 1, 0] * a[0] + minv[tri, 1, 1] * a[1]
        exits[0, 0], exits[0, 1], exits[0, 2] = l1, d1, e1
        exits[1, 0], exits[1, 1], exits[1, 2] = l2, d2, e2
        exits[2, 0], exits[2, 1], exits[2, 2] = 1.0 - l1 - l2, -d1 - d2, -e1 - e2
        exits[3, 0], exits[3, 1], exits[3, 2] = gp[0] + (i + 1) * gp[2] - p[0], -v[0], -a[0]
        exits[4, 0], exits[4, 1], exits[4, 2] = p[0] - gp[0] - i * gp[2], v[0], a[0]
        exits[5, 0], exits[5, 1], exits[5, 2] = gp[1] + (j + 1) * gp[3] - p[1], -v[1], -a[1]
        exits[6, 0], exits[6, 1], exits[6, 2] = p[1] - gp[1] - j * gp[3], v[1], a[1]
        te = t_zero
        ev = 0                                      # 0 zero speed, 1..3 edge (l1, l2, l0), 4..7 cell side
        for e in range(7):                          # the earliest exit; a tie keeps the first row
            tq = _exit_time(exits[e, 0], exits[e, 1], exits[e, 2])
            if tq < te:
                te, ev = tq, e + 1
        if not np.isfinite(te):
            code = ROLL_STOPPED                     # cannot happen for a moving boulder; never loop forever
            break
        forest_hit = False
        fi = -1
        if has_forest:
            fi = fidx[j * ncols + i]
            if fi >= 0:
                # horizontal path length of the step (chord), stems hit at rate per metre
                dxh = v[0] * te + 0.5 * a[0] * te * te
                dyh = v[1] * te + 0.5 * a[1] * te * te
                L = math.sqrt(dxh * dxh + dyh * dyh)
                lam = f_rate[fi] * (f_dbh[fi] + 2.0 * R)   # stems hit per metre [1/m]
                dl = lam * L
                if dl > tau[0] and L > 0:
                    te = te * tau[0] / dl            # linear in distance within the step (short step)
                    forest_hit = True
                    ev = -1
                else:
                    tau[0] -= dl
        E_a = 0.5 * m * sp * sp
        if rec:
            cnt[1] = _path_row(k, cnt[1], path_buf, b, st[0], p, v, 3.0)
        if ns:
            for si in range(ns):
                ex, ey = S1[si, 0] - S0[si, 0], S1[si, 1] - S0[si, 1]
                c0 = ex * (p[1] - S0[si, 1]) - ey * (p[0] - S0[si, 0])
                c1 = ex * v[1] - ey * v[0]
                c2 = ex * a[1] - ey * a[0]
                c_end = c0 + c1 * te + 0.5 * c2 * te * te
                if (c0 > 0 and c_end > 0) or (c0 < 0 and c_end < 0):
                    continue                        # same side at both ends of a ~1 m step: no crossing
                tc = _exit_time(c0, c1, c2) if c0 >= 0 else _exit_time(-c0, -c1, -c2)
                if tc <= te:
                    xc = p[0] + v[0] * tc + 0.5 * a[0] * tc * tc
                    yc = p[1] + v[1] * tc + 0.5 * a[1] * tc * tc
                    ee = ex * ex + ey * ey
                    uu = ((xc - S0[si, 0]) * ex + (yc - S0[si, 1]) * ey) / ee if ee > 0 else -1.0
                    if uu >= 0 and uu <= 1:
                        vcx, vcy, vcz = v[0] + a[0] * tc, v[1] + a[1] * tc, v[2] + a[2] * tc
                        Ec = 0.5 * m * (vcx * vcx + vcy * vcy + vcz * vcz)
                        # rolling: the centre is on the surface, passing height 0
                        _line_record(k, seg_line[si], 0.0, Ec, st[0] + tc, xc, yc, l_cross, l_h, l_e, l_t, l_xy)
        for q in range(3):
            p[q] += v[q] * te + 0.5 * a[q] * te * te
            v[q] += a[q] * te
        st[0] += te
        f = zdiss[zi]
        if f > 0:
            fac = (1.0 - f) ** te                   # fraction f of the speed removed per second of rolling
            for q in range(3):
                v[q] *= fac
        if forest_hit:
            fac = math.sqrt(1.0 - f_loss[fi])
            for q in range(3):
                v[q] *= fac
            tau[0] = -math.log(1.0 - _uniform(s))
        E_b = 0.5 * m * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        cnt[0] = _cell_record(k, j * ncols + i, max(E_a, E_b), 0.0, cell_bk, cell_E, cell_H, cnt[0])
        if ev == 0:
            if gtn <= fr:
                v[0] = v[1] = v[2] = 0.0
                code = ROLL_STOPPED
                break
            # turning point on a facet too steep to hold: rolls back (from near rest it accelerates down
            # the fall line); oscillations narrower than the boulder's radius mean it rests in a pit (a
            # sphere bridges it). A pit needs two facets: an edge crossed since the previous turning point
            # and this facet's fall line leading back to it. Two turning points on one plane are an
            # artefact of the resistance direction lagging by a step (a slow boulder's direction turns
            # within the step), not a rest: a boulder released almost at rest on a steep facet rolls on.
            if (crossed and np.isfinite(tx_turn) and math.hypot(p[0] - tx_turn, p[1] - ty_turn) < R
                    and gtx * (tx_turn - p[0]) + gty * (ty_turn - p[1]) > 0):
                v[0] = v[1] = v[2] = 0.0
                code = ROLL_STOPPED
                break
            tx_turn, ty_turn = p[0], p[1]
            crossed = False
        elif ev >= 4:
            if ev == 4:
                i += 1
            elif ev == 5:
                i -= 1
            elif ev == 6:
                j += 1
            else:
                j -= 1
            if i < 0 or i >= ncols or j < 0 or j >= nrows:
                code = ROLL_LEFT
                break
        elif ev >= 1:
            nb = nbr[tri, ev - 1]
            if nb < 0:
                code = ROLL_TAKEOFF                 # the surface ends (hole or mesh border): fall
                break
            m0, m1, m2 = normals[nb, 0], normals[nb, 1], normals[nb, 2]
            w = v[0] * m0 + v[1] * m1 + v[2] * m2
            if w < -vn_roll:
                code = ROLL_TAKEOFF                 # a real impact on the next facet (the flight finds it)
                break
            if w > vn_min:
                # convex edge: the boulder takes off if the parabola it starts clears the next facet,
                # i.e. the facet falls away faster than the parabola (hop time 2 w / (g n_z) longer than
                # the time to cross the facet); a shorter hop would land on it again: stays in contact
                t_hop = 2.0 * w / (g * m2)
                q0 = p[0] - tp0[nb, 0]
                q1 = p[1] - tp0[nb, 1]
                b1 = minv[nb, 0, 0] * q0 + minv[nb, 0, 1] * q1
                b2 = minv[nb, 1, 0] * q0 + minv[nb, 1, 1] * q1
                c1 = minv[nb, 0, 0] * v[0] + minv[nb, 0, 1] * v[1]
                c2 = minv[nb, 1, 0] * v[0] + minv[nb, 1, 1] * v[1]
                t_x = np.inf
                if c1 < 0:
                    t_x = min(t_x, max(b1, 0.0) / -c1)
                if c2 < 0:
                    t_x = min(t_x, max(b2, 0.0) / -c2)
                if c1 + c2 > 0:
                    t_x = min(t_x, max(1.0 - b1 - b2, 0.0) / (c1 + c2))
                if t_hop > t_x:
                    code = ROLL_TAKEOFF
                    break
            # stays in contact: the normal part of the velocity is absorbed (as the landing of the
            # short hop would absorb it)
            v[0] -= w * m0
            v[1] -= w * m1
            v[2] -= w * m2
            tri = nb
            crossed = True
            if not _inside(tp0, minv, nb, p[0], p[1]):
                # crossed next to a vertex: continue on the triangle that holds the point
                bk = j * ncols + i
                for kk in range(table.shape[1]):
                    tq_ = table[bk, kk]
                    if tq_ >= 0 and _inside(tp0, minv, tq_, p[0], p[1]):
                        tri = tq_
                        break
    if code == ROLL_TAKEOFF:
        # fly from the surface itself: next to a vertex the facet left may lie below a third one
        hz = _height(table, plane, tp0, minv, gp, ncols, nrows, p[0], p[1])
        if np.isfinite(hz) and hz > p[2]:
            p[2] = hz
    # spin of rolling without slip: R omega . (u x n) = -|v|
    sp = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if sp > 0:
        n0, n1, n2 = normals[tri, 0], normals[tri, 1], normals[tri, 2]
        ux, uy, uz = v[0] / sp, v[1] / sp, v[2] / sp
        om[0] = -(sp / R) * (uy * n2 - uz * n1)
        om[1] = -(sp / R) * (uz * n0 - ux * n2)
        om[2] = -(sp / R) * (ux * n1 - uy * n0)
    else:
        om[0] = om[1] = om[2] = 0.0
    return code


# ------------------------------------------------------------------------------------- one boulder
@njit(cache=True)
def flight_arc_length(h, vz, g, T):
    """Length [m] of the parabola with horizontal speed ``h`` [m/s] and initial vertical speed ``vz`` over [0, T] [s]."""
    ua, ub = vz, vz - g * T
    if h < 1e-12:
        return (0.5 * ua * abs(ua) - 0.5 * ub * abs(ub)) / g
    fa = 0.5 * (ua * math.sqrt(h * h + ua * ua) + h * h * math.asinh(ua / h))
    fb = 0.5 * (ub * math.sqrt(h * h + ub * ub) + h * h * math.asinh(ub / h))
    return (fa - fb) / g


@njit(cache=True)
def flight_speed_cubed_integral(h, vz, g, T):
    """``int_0^T |v|^3 dt`` [m^3/s^2] along the parabola (closed form): the work of quadratic drag is ``m k`` times it."""
    ua, ub = vz, vz - g * T
    if h < 1e-12:
        return (0.25 * ua ** 3 * abs(ua) - 0.25 * ub ** 3 * abs(ub)) / g
    h2 = h * h
    fa = ua * (2.0 * ua * ua + 5.0 * h2) * math.sqrt(h2 + ua * ua) / 8.0 + 3.0 * h2 * h2 / 8.0 * math.asinh(ua / h)
    fb = ub * (2.0 * ub * ub + 5.0 * h2) * math.sqrt(h2 + ub * ub) / 8.0 + 3.0 * h2 * h2 / 8.0 * math.asinh(ub / h)
    return (fa - fb) / g


@njit(cache=True)
def drag_factor(k, h, vz, g, T):
    """Speed factor [-] at the end of a flight of ``T`` [s] for quadratic drag ``dv/dt = -k |v| v`` (k [1/m]).

    The drag work along the (drag-free) parabola, ``m k int |v|^3 dt``, is taken from the kinetic energy at
    the end: ``f = sqrt(1 - 2 k int |v|^3 dt / |v_end|^2)`` (first order in k; see docs/trajectory.md).
    """
    ub = vz - g * T
    e2 = h * h + ub * ub
    if e2 <= 0:
        return 1.0
    return math.sqrt(max(1.0 - 2.0 * k * flight_speed_cubed_integral(h, vz, g, T) / e2, 0.0))


@njit(cache=True, inline="always")
def _new_flight(k, b, t0, p0, v0, z_floor, g, rec, cnt, path_buf):
    """Start a flight at ``p0`` [m] with ``v0`` [m/s] at time ``t0`` [s] (after a bounce or a tree hit).

    Records the path sample (kind 1) when the boulder's path is recorded (``rec``; ``cnt[1]`` counts the
    rows) and returns the walk's fresh state ``(ta, h_end_t, tf)``: bucket entry time 0, no previous
    step end, time to the floor [s].
    """
    if rec:
        cnt[1] = _path_row(k, cnt[1], path_buf, b, t0, p0, v0, 1.0)
    return 0.0, -1.0, _floor_time(v0[2], p0[2], z_floor, g)


@njit(cache=True)
def _one(k, b, s, P, V, radius, mass, u_par,
         table, plane, tp0, minv, normals, nbr, gp, ncols, nrows, z_floor,
         zkind, zgp, zncols, znrows, zidx, zdefault, zR, zshape, zmu, zdiss,
         law_kind, cl, nodes_r, n_nodes, node_off, node_cnt, Mdraw, Ldraw, Mmean, Lmean,
         deviation, dev_lo, dev_hi, dev_cdf, clamp,
         S0, S1, seg_line,
         drag_c, fidx, f_rate, f_dbh, f_ht, f_loss,
         vn_min, stop_energy, stop_speed, max_impacts, max_steps, record_paths, record_impacts, friction, vn_roll,
         energy_cap, g,
         reason, stop_pos, stop_time, n_imp, n_steps, max_energy, n_clamped, n_capped, err,
         l_cross, l_h, l_e, l_t, l_xy,
         imp_buf, imp_n, cell_bk, cell_E, cell_H, cell_n, path_buf, path_n):
    cap_i = imp_buf.shape[1]
    K = table.shape[1]
    p0 = P[k].copy()
    v0 = V[k].copy()
    R = radius[k]
    m = mass[k]
    inertia = 0.4 * m * R * R
    k_drag = drag_c * R * R / m                     # quadratic drag dv/ds = -k_drag v [1/m]
    om = np.zeros(3)
    t0 = 0.0
    rec = b < record_paths
    nI = 0
    nimp = 0
    emax = 0.5 * m * (v0[0] ** 2 + v0[1] ** 2 + v0[2] ** 2)
    ncl = 0
    ncap = 0
    cnt = np.zeros(3, np.int64)                     # cells, path rows, steps (shared with roll())
    st = np.zeros(1)
    tau = np.zeros(1)
    has_forest = f_rate.shape[0] > 0
    if has_forest:
        tau[0] = -math.log(1.0 - _uniform(s))      # optical depth to the next tree hit
    nrm = np.empty(3)
    tdir = np.empty(3)
    wv = np.empty(3)
    dsd = np.empty(3)
    nxt = np.empty(3)
    tre = np.empty(3)
    vre = np.empty(3)
    omre = np.empty(3)
    vi = np.empty(3)
    pi_ = np.empty(3)
    Vin = np.empty(3)
    Vre = np.empty(3)
    A = np.empty(9)
    z9 = np.empty(9)
    ns = S0.shape[0]
    # start
    i, j = _cell_index(p0[0], p0[1], gp)
    if i < 0 or i >= ncols or j < 0 or j >= nrows or not np.isfinite(p0[2]):
        reason[k] = 4
        stop_pos[k, :] = p0
        stop_time[k] = 0.0
        max_energy[k] = emax
        return
    if rec:
        cnt[1] = _path_row(k, cnt[1], path_buf, b, t0, p0, v0, 0.0)
    ta = 0.0
    tf = _floor_time(v0[2], p0[2], z_floor, g)
    code = 0
    T_end = 0.0
    h_end_t = -1.0                                  # time [s] and height [m] at the end of the last step
    h_end = -np.inf
    while True:
        cnt[2] += 1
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
        h2 = vx * vx + vy * vy
        # forest: stems hit along the part of the flight below the tree height
        fhit = False
        fi = -1
        if has_forest and np.isfinite(te) and te > ta:
            fi = fidx[bk]
            if fi >= 0:
                ht = f_ht[fi]
                za = p0[2] + vz * ta - 0.5 * g * ta * ta - _height(table, plane, tp0, minv, gp, ncols, nrows,
                                                                   p0[0] + vx * ta, p0[1] + vy * ta)
                zb = p0[2] + vz * te - 0.5 * g * te * te - _height(table, plane, tp0, minv, gp, ncols, nrows,
                                                                   p0[0] + vx * te, p0[1] + vy * te)
                if not np.isfinite(za):
                    za = 0.0
                if not np.isfinite(zb):
                    zb = 0.0
                # eligible interval (height above ground concave within a facet: linear split at ht)
                if za < ht and zb < ht:
                    e0, e1 = ta, te
                elif za < ht:
                    e0, e1 = ta, ta + (te - ta) * (ht - za) / (zb - za)
                elif zb < ht:
                    e0, e1 = te - (te - ta) * (ht - zb) / (za - zb), te
                else:
                    e0, e1 = ta, ta
                lam = f_rate[fi] * (f_dbh[fi] + 2.0 * R) * math.sqrt(h2)     # hits per second
                dl = lam * (e1 - e0)
                if dl > tau[0]:
                    te = e0 + tau[0] / lam
                    fhit = True
                    hit = False
                else:
                    tau[0] -= dl
        # per-cell maxima on [ta, te]
        te_f = te if np.isfinite(te) else ta
        vza = vz - g * ta
        vzb = vz - g * te_f
        E_seg = 0.5 * m * max(h2 + vza * vza, h2 + vzb * vzb)
        H_seg = -np.inf
        for q in range(K + 2):
            if q == 0:
                if ta > 0 and ta == h_end_t:
                    H_seg = h_end                 # the previous step ended here (same point, same time)
                    continue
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
            if q == 1:
                h_end_t = te_f
                h_end = zq - hz if np.isfinite(hz) else -np.inf
            if np.isfinite(hz) and zq - hz > H_seg:
                H_seg = zq - hz
        if not np.isfinite(H_seg):
            H_seg = np.nan
        cnt[0] = _cell_record(k, bk, E_seg, H_seg, cell_bk, cell_E, cell_H, cnt[0])
        if E_seg > emax:
            emax = E_seg
        if rec and ta > 0:
            pi_[0] = p0[0] + vx * ta
            pi_[1] = p0[1] + vy * ta
            pi_[2] = p0[2] + vz * ta - 0.5 * g * ta * ta
            nxt[0], nxt[1], nxt[2] = vx, vy, vza
            cnt[1] = _path_row(k, cnt[1], path_buf, b, t0 + ta, pi_, nxt, 0.0)
        # advance the walk when the flight goes on
        left = False
        if not hit and not fhit:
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
        if left or hit or fhit:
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
                        _line_record(k, seg_line[si], Hc, Ec, t0 + tc, xc, yc, l_cross, l_h, l_e, l_t, l_xy)
        if left:
            code = 2
            T_end = T
            break
        if fhit:
            # tree hit: a fraction f_loss of the kinetic energy is lost, direction kept; new flight from there
            th = te
            fac = math.sqrt(1.0 - f_loss[fi])
            if k_drag > 0:
                fac *= drag_factor(k_drag, math.sqrt(h2), vz, g, th)
            p0[0] += vx * th
            p0[1] += vy * th
            p0[2] += vz * th - 0.5 * g * th * th
            v0[0], v0[1], v0[2] = vx * fac, vy * fac, (vz - g * th) * fac
            for q in range(3):
                om[q] *= fac
            t0 += th
            tau[0] = -math.log(1.0 - _uniform(s))
            i, j = _cell_index(p0[0], p0[1], gp)
            ta, h_end_t, tf = _new_flight(k, b, t0, p0, v0, z_floor, g, rec, cnt, path_buf)
        if hit:
            th = t_hit
            pi_[0] = p0[0] + vx * th
            pi_[1] = p0[1] + vy * th
            pi_[2] = p0[2] + vz * th - 0.5 * g * th * th
            vi[0], vi[1], vi[2] = vx, vy, vz - g * th
            if k_drag > 0:
                # air drag as a per-flight correction: the drag work along the parabola taken at its end
                fac = drag_factor(k_drag, math.sqrt(h2), vz, g, th)
                for q in range(3):
                    vi[q] *= fac
            for q in range(3):
                nrm[q] = normals[tri_hit, q]
            zi = _zone_at(pi_[0], pi_[1], zkind, zgp, zncols, znrows, zidx, zdefault)
            rb_rm = R / zR[zi]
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
            f_z = zdiss[zi]
            delta = 0.0
            start_roll = friction and abs(Vin[1]) < vn_roll
            if start_roll:
                # contact too soft for a bounce: rolling starts. Angular momentum about the contact point
                # is kept (sliding friction brings the sphere to rolling without slip):
                # v_roll = (v_t + (I / m R^2) R omega_forward) / (1 + I / m R^2), R omega_forward = -Vin_w
                vr = max((vt - 0.4 * Vin[2]) / 1.4, 0.0) * (1.0 - f_z)
                Vre[0], Vre[1], Vre[2] = vr, 0.0, -vr
                for q in range(3):
                    vre[q] = vr * tdir[q]
                    omre[q] = (-vr / R) * wv[q]
                rolled = True
            else:
                # operator A
                if law_kind == 0:
                    sh = zshape[zi]
                    if sh < 0:
                        err[k] = 1 + zi
                        code = 3
                        T_end = 0.0
                        break
                    _normals(s, z9)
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
                            cnt_ = node_cnt[sh, node]
                            d = min(int(up * cnt_), cnt_ - 1) + node_off[sh, node]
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
                if deviation:
                    uc = _uniform(s)
                    kc = 0
                    while kc < len(dev_cdf) - 1 and uc >= dev_cdf[kc]:
                        kc += 1
                    delta = dev_lo[kc] + (dev_hi[kc] - dev_lo[kc]) * _uniform(s)
                for r_ in range(3):
                    Vre[r_] = A[3 * r_] * Vin[0] + A[3 * r_ + 1] * Vin[1] + A[3 * r_ + 2] * Vin[2]
                if f_z > 0:
                    for q in range(3):
                        Vre[q] *= 1.0 - f_z         # zone dissipation: a fraction of the reflected velocity
                if energy_cap:
                    # a soil impact cannot create energy: scale (v_t, v_n, R w) together (same direction in
                    # the reflected plane) so that 0.5 m |v|^2 + 0.5 I w^2 does not exceed its incident value
                    # (in units of m / 2: I / (m R^2) = 0.4); draws nothing
                    lim = _dot(vi, vi) + 0.4 * R * R * _dot(om, om)
                    e2 = Vre[0] ** 2 + Vre[1] ** 2 + 0.4 * Vre[2] ** 2
                    if e2 > lim:
                        sc = math.sqrt(lim / e2)
                        for q in range(3):
                            Vre[q] *= sc
                        ncap += 1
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
            E_in = 0.5 * m * _dot(vi, vi) + 0.5 * inertia * _dot(om, om)
            E_out = 0.5 * m * _dot(vre, vre) + 0.5 * inertia * _dot(omre, omre)
            nimp += 1
            if b < record_impacts:
                if nI < cap_i:
                    row = imp_buf[k, nI]
                    row[0] = b
                    row[1] = t0 + th
                    row[2], row[3], row[4] = pi_[0], pi_[1], pi_[2]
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
            for q in range(3):
                p0[q] = pi_[q]
                v0[q] = vre[q]
                om[q] = omre[q]
            if start_roll:
                st[0] = t0
                rc = roll(k, b, s, p0, v0, om, tri_hit, st, R, m,
                          table, plane, tp0, minv, normals, nbr, gp, ncols, nrows,
                          zkind, zgp, zncols, znrows, zidx, zdefault, zmu, zdiss,
                          fidx, f_rate, f_dbh, f_ht, f_loss, tau,
                          S0, S1, seg_line, vn_min, vn_roll, max_steps, rec, g,
                          cnt, l_cross, l_h, l_e, l_t, l_xy, cell_bk, cell_E, cell_H, path_buf)
                t0 = st[0]
                if rc == ROLL_STOPPED:
                    code = 1
                    T_end = 0.0
                    break
                if rc == ROLL_LEFT:
                    code = 2
                    T_end = 0.0
                    break
                if rc == ROLL_LIMIT:
                    code = 3
                    T_end = 0.0
                    break
            else:
                thr = stop_energy if np.isfinite(stop_energy) else 0.5 * m * stop_speed ** 2
                if E_out < thr:
                    code = 1
                    T_end = 0.0
                    break
            p0[2] += LIFT
            i, j = _cell_index(p0[0], p0[1], gp)
            i, j = _clamp_cell(i, j, ncols, nrows)
            ta, h_end_t, tf = _new_flight(k, b, t0, p0, v0, z_floor, g, rec, cnt, path_buf)
        if nimp >= max_impacts or cnt[2] >= max_steps:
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
        nxt[0], nxt[1], nxt[2] = v0[0], v0[1], v0[2] - g * T
        cnt[1] = _path_row(k, cnt[1], path_buf, b, t0 + T, stop_pos[k], nxt, 2.0)
    for q in range(cnt[0] if cnt[0] < cell_E.shape[1] else cell_E.shape[1]):
        if cell_E[k, q] > emax:
            emax = cell_E[k, q]
    n_imp[k] = nimp
    n_steps[k] = cnt[2]
    max_energy[k] = emax
    n_clamped[k] = ncl
    n_capped[k] = ncap
    imp_n[k] = nI
    cell_n[k] = cnt[0]
    path_n[k] = cnt[1]


@njit(cache=True, parallel=True)
def run_chunk(bidx, states, P, V, radius, mass, u_par, *args):
    """Simulate the boulders ``bidx`` (outputs indexed by position in ``bidx``).

    ``states`` are their xoshiro256** states (:func:`boulder_streams`); ``P, V, radius, mass, u_par``
    and ``args`` (the terrain, zone, law, line, extension, setting, output and buffer arrays) are
    :func:`_one`'s arguments after ``k, b, s``, in its order, passed through unchanged.
    """
    for k in prange(len(bidx)):
        s = states[k].copy()
        _one(k, bidx[k], s, P, V, radius, mass, u_par, *args)
