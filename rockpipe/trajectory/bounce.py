"""Bounce laws and the 3D impact operator.

2D generalised velocity (paper eq. 8, sign convention of :mod:`rockpipe.dem`):
``V = (v_t, v_n, R_b omega)`` in the incident plane with basis
``(t, n, w = t x n)``: ``t`` the unit tangential direction of the incident
velocity, ``n`` the upward terrain normal, ``omega`` the spin component
along ``w`` (counter-clockwise positive in the 2D (t, n) frame, so rolling
forward without slip has ``R_b omega = -v_t``). Incident ``v_n < 0``,
reflected ``v_n > 0``, hence ``a_yy < 0``.

A bounce law provides

* ``draw_parameters(rng, n, use_mean=False) -> params`` -- one epistemic
  parameter set per trajectory (an array of length ``n``);
* ``draw_A(params, grain_shape, rb_rm, rng) -> ndarray (m, 3, 3)`` -- one
  aleatoric operator per impact, for the impacting trajectories'
  ``params`` and the local ``grain_shape`` and ``R_b/R_m``.

Selection rule of :class:`MatrixBounceLaw`: parameters are fitted at
nodes ``(shape, R_b/R_m)``. For a given shape and ``r = R_b/R_m`` between
two nodes ``r_k <= r <= r_k+1``, with ``w = (r - r_k) / (r_k+1 - r_k)``,
the operator is ``vec(A) = (1-w) (M_k + L_k z) + w (M_k+1 + L_k+1 z)``
with one standard-normal ``z`` shared by both nodes and ``L`` the
Cholesky factor of ``Sigma_a``: mean and Cholesky factor are linearly
interpolated, which reproduces the node distributions exactly and gives a
valid (positive semi-definite) covariance in between. Outside the fitted
range ``r`` is clamped to the nearest node and :attr:`MatrixBounceLaw.n_clamped`
is incremented (the simulation reports it and warns once). The posterior
draw used at each node is ``floor(u * n_draws_node)`` with one uniform
``u`` per trajectory, so nodes with different draw counts are allowed.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from rockpipe.errors import InputError

#: Dorren et al. (2004) deviation classes: (low [deg], high [deg], probability).
#: The reference paper prints 74 %, 24 % and 4 % (sum 102 %); the third class
#: takes the remainder, 2 %.
DEVIATION_CLASSES = ((0.0, 22.5, 0.74), (22.5, 45.0, 0.24), (45.0, 55.0, 0.02))


@runtime_checkable
class BounceLaw(Protocol):
    """Protocol of a bounce law (see module docstring)."""

    def draw_parameters(self, rng: np.random.Generator, n: int, use_mean: bool = False) -> np.ndarray:
        ...

    def draw_A(self, params: np.ndarray, grain_shape: np.ndarray, rb_rm: np.ndarray,
               rng: np.random.Generator) -> np.ndarray:
        ...


class MatrixBounceLaw:
    """Stochastic bouncing model with posterior draws of (M_a, Sigma_a) per fitted node.

    Parameters
    ----------
    nodes : dict
        ``{(grain_shape, rb_rm): (M_a_draws [n, 9], Sigma_a_draws [n, 9, 9])}``;
        vec(A) row-major ``a_xx a_xy a_xw a_yx a_yy a_yw a_wx a_wy a_ww`` [-].
        A single draw may be given as shapes ``[9]`` and ``[9, 9]``.
    """

    def __init__(self, nodes: dict):
        if not nodes:
            raise InputError("bounce-law nodes", nodes, "at least one (shape, R_b/R_m) node")
        self._shapes: dict[str, tuple[np.ndarray, list]] = {}
        by_shape: dict[str, list] = {}
        for (shape, r), (M, S) in nodes.items():
            M = np.atleast_2d(np.asarray(M, float))
            S = np.asarray(S, float)
            S = S[None] if S.ndim == 2 else S
            if M.shape[1:] != (9,) or S.shape[1:] != (9, 9) or len(M) != len(S):
                raise InputError(f"node ({shape}, {r})", (M.shape, S.shape), "M_a [n, 9] and Sigma_a [n, 9, 9]")
            L = np.linalg.cholesky(0.5 * (S + S.transpose(0, 2, 1)) + 1e-14 * np.eye(9))
            Sm = S.mean(0)
            Lm = np.linalg.cholesky(0.5 * (Sm + Sm.T) + 1e-14 * np.eye(9))
            by_shape.setdefault(str(shape), []).append((float(r), M, L, M.mean(0), Lm))
        for shape, items in by_shape.items():
            items.sort(key=lambda it: it[0])
            self._shapes[shape] = (np.array([it[0] for it in items]), items)
        #: Number of impacts whose R_b/R_m was clamped to the fitted range.
        self.n_clamped = 0

    @property
    def shapes(self) -> tuple[str, ...]:
        """Grain shapes with fitted nodes."""
        return tuple(self._shapes)

    def rb_rm_range(self, shape: str) -> tuple[float, float]:
        """Fitted R_b/R_m range [-] of a shape."""
        r = self._shapes[shape][0]
        return float(r[0]), float(r[-1])

    def draw_parameters(self, rng: np.random.Generator, n: int, use_mean: bool = False) -> np.ndarray:
        """Epistemic draw per trajectory: a uniform ``u`` in [0, 1) (NaN = posterior mean).

        Parameters
        ----------
        rng : numpy.random.Generator
        n : int
            Number of trajectories.
        use_mean : bool
            Use the posterior means of M_a and Sigma_a for every trajectory.
        """
        return np.full(n, np.nan) if use_mean else rng.random(n)

    def _node(self, item, u):
        _, M, L, Mm, Lm = item
        d = np.minimum((np.nan_to_num(u) * len(M)).astype(int), len(M) - 1)
        mean = np.isnan(u)
        return np.where(mean[:, None], Mm, M[d]), np.where(mean[:, None, None], Lm, L[d])

    def draw_A(self, params, grain_shape, rb_rm, rng: np.random.Generator) -> np.ndarray:
        """Draw one operator A per impact.

        Parameters
        ----------
        params : array_like, shape (m,)
            Per-trajectory parameters of the impacting boulders.
        grain_shape : array_like of str, shape (m,) or scalar
            Local soil grain shape.
        rb_rm : array_like, shape (m,) or scalar
            Local R_b/R_m [-].
        rng : numpy.random.Generator

        Returns
        -------
        ndarray, shape (m, 3, 3)
        """
        u = np.atleast_1d(np.asarray(params, float))
        m = len(u)
        shapes = np.broadcast_to(np.asarray(grain_shape, dtype=object), (m,))
        r = np.broadcast_to(np.asarray(rb_rm, float), (m,)).copy()
        z = rng.standard_normal((m, 9))
        out = np.empty((m, 9))
        for shape in np.unique(shapes.astype(str)):
            if shape not in self._shapes:
                raise InputError("grain shape", shape, f"one of the fitted shapes {self.shapes}")
            sel = np.nonzero(shapes.astype(str) == shape)[0]
            nodes_r, items = self._shapes[shape]
            rs = r[sel]
            clamp = (rs < nodes_r[0]) | (rs > nodes_r[-1])
            self.n_clamped += int(clamp.sum())
            rs = np.clip(rs, nodes_r[0], nodes_r[-1])
            if len(nodes_r) == 1:
                M, L = self._node(items[0], u[sel])
                out[sel] = M + np.einsum("nij,nj->ni", L, z[sel])
                continue
            k = np.clip(np.searchsorted(nodes_r, rs, side="right") - 1, 0, len(nodes_r) - 2)
            w = (rs - nodes_r[k]) / (nodes_r[k + 1] - nodes_r[k])
            for kk in np.unique(k):
                s2 = k == kk
                idx = sel[s2]
                M0, L0 = self._node(items[kk], u[idx])
                M1, L1 = self._node(items[kk + 1], u[idx])
                ww = w[s2]
                M = (1 - ww)[:, None] * M0 + ww[:, None] * M1
                L = (1 - ww)[:, None, None] * L0 + ww[:, None, None] * L1
                out[idx] = M + np.einsum("nij,nj->ni", L, z[idx])
        return out.reshape(m, 3, 3)


class ClassicalBounceLaw:
    """Classical restitution coefficients R_t, R_n drawn per impact (paper eq. 12).

    ``A = [[R_t, 0, 0], [0, -R_n, 0], [c, 0, 0]]`` with ``c = -R_t`` if
    ``rolling_spin`` (reflected spin of rolling without slip) else 0 (spin
    ignored). R_t, R_n ~ Normal(mean, sd) clipped to [0, 1].

    Parameters
    ----------
    rn_mean, rn_sd : float
        Normal restitution coefficient mean and standard deviation [-].
    rt_mean, rt_sd : float
        Tangential restitution coefficient mean and standard deviation [-].
    rolling_spin : bool
        Set the reflected spin to rolling without slip.
    """

    def __init__(self, rn_mean: float = 0.35, rn_sd: float = 0.05, rt_mean: float = 0.8, rt_sd: float = 0.05,
                 rolling_spin: bool = False):
        self.rn_mean, self.rn_sd, self.rt_mean, self.rt_sd = rn_mean, rn_sd, rt_mean, rt_sd
        self.rolling_spin = rolling_spin
        self.n_clamped = 0

    def draw_parameters(self, rng: np.random.Generator, n: int, use_mean: bool = False) -> np.ndarray:
        """No epistemic part: returns zeros (length ``n``)."""
        return np.zeros(n)

    def draw_A(self, params, grain_shape, rb_rm, rng: np.random.Generator) -> np.ndarray:
        """One diagonal operator per impact, shape (m, 3, 3)."""
        m = len(np.atleast_1d(params))
        rt = np.clip(rng.normal(self.rt_mean, self.rt_sd, m), 0.0, 1.0)
        rn = np.clip(rng.normal(self.rn_mean, self.rn_sd, m), 0.0, 1.0)
        A = np.zeros((m, 3, 3))
        A[:, 0, 0] = rt
        A[:, 1, 1] = -rn
        if self.rolling_spin:
            A[:, 2, 0] = -rt
        return A


def default_test_law(rb_rm=(1.0, 5.0), shape: str = "disc", sd: float = 0.03) -> MatrixBounceLaw:
    """Synthetic :class:`MatrixBounceLaw` with plausible values (for tests and demos).

    M_a = a_xx 0.7, a_yy -0.35, a_ww 0.3 with small couplings; Sigma_a = sd^2 I.
    """
    M = np.array([0.70, 0.02, -0.05, 0.02, -0.35, 0.01, 0.15, 0.02, 0.30])
    S = (sd ** 2) * np.eye(9)
    return MatrixBounceLaw({(shape, float(r)): (M[None], S[None]) for r in rb_rm})


def sample_deviation(n: int, rng: np.random.Generator, classes=DEVIATION_CLASSES) -> np.ndarray:
    """Deviation-angle magnitudes [deg]: class by probability, uniform within the class.

    Parameters
    ----------
    n : int
        Number of angles.
    rng : numpy.random.Generator
    classes : sequence of (low [deg], high [deg], probability)
        Probabilities are normalised to sum 1.
    """
    lo = np.array([c[0] for c in classes])
    hi = np.array([c[1] for c in classes])
    p = np.array([c[2] for c in classes], float)
    k = rng.choice(len(p), size=n, p=p / p.sum())
    return lo[k] + (hi[k] - lo[k]) * rng.random(n)


def steepest_descent(normal) -> np.ndarray:
    """Unit steepest-descent direction in the tangent plane [-] (zero on flat ground), shape (..., 3)."""
    n = np.asarray(normal, float)
    d = -np.array([0.0, 0.0, 1.0]) + n[..., 2:3] * n          # -(e_z - (e_z.n) n)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    return np.where(norm > 1e-9, d / np.where(norm > 0, norm, 1), 0.0)


def deviate(t, n, delta_deg, rng: np.random.Generator | None = None, clamp: bool = True) -> np.ndarray:
    """Rotate tangential directions about the normal by ``delta`` towards steepest descent.

    Parameters
    ----------
    t : ndarray, shape (m, 3)
        Unit tangential directions of the incident planes [-].
    n : ndarray, shape (m, 3)
        Unit upward normals [-].
    delta_deg : ndarray, shape (m,)
        Deviation magnitudes [deg].
    rng : numpy.random.Generator, optional
        Picks the sense of rotation on flat ground (no descent direction);
        without it flat ground gives no deviation.
    clamp : bool
        Do not rotate past the steepest-descent direction (the deviation is
        ``min(delta, angle(t, d))``).

    Returns
    -------
    ndarray, shape (m, 3)
        Unit tangential directions of the reflected planes [-].
    """
    d = steepest_descent(n)
    flat = np.linalg.norm(d, axis=1) == 0
    nxt = np.cross(n, t)
    sense = np.sign(np.einsum("ij,ij->i", nxt, d))
    sense[sense == 0] = 1.0                      # t along +-d: either sense
    delta = np.deg2rad(np.asarray(delta_deg, float))
    if clamp:
        ang = np.arccos(np.clip(np.einsum("ij,ij->i", t, d), -1, 1))
        delta = np.where(flat, delta, np.minimum(delta, ang))
    if rng is not None:
        flat_sense = rng.choice([-1.0, 1.0], len(t))
    else:
        flat_sense = np.zeros(len(t))
    delta = delta * np.where(flat, flat_sense, sense)
    return np.cos(delta)[:, None] * t + np.sin(delta)[:, None] * nxt


def incident_frame(v, n):
    """Incident-plane basis and 2D velocity.

    Parameters
    ----------
    v : ndarray, shape (m, 3)
        Incident velocity [m/s].
    n : ndarray, shape (m, 3)
        Unit upward normal [-].

    Returns
    -------
    t : ndarray (m, 3)
        Unit tangential direction [-] (steepest descent, or an arbitrary
        horizontal direction on flat ground, when the tangential velocity is zero).
    vt, vn : ndarray (m,)
        Tangential (>= 0) and normal velocity components [m/s].
    """
    vn = np.einsum("ij,ij->i", v, n)
    vt_vec = v - vn[:, None] * n
    vt = np.linalg.norm(vt_vec, axis=1)
    fallback = steepest_descent(n)
    flat = np.linalg.norm(fallback, axis=1) == 0
    ex = np.array([1.0, 0.0, 0.0])
    fb2 = ex - (n @ ex)[:, None] * n
    fb2 /= np.linalg.norm(fb2, axis=1, keepdims=True)
    fallback = np.where(flat[:, None], fb2, fallback)
    small = vt < 1e-12
    t = np.where(small[:, None], fallback, vt_vec / np.where(small, 1.0, vt)[:, None])
    return t, np.where(small, 0.0, vt), vn


def cap_energy(V_re, v, omega, radius):
    """Energy cap of an impact: scale the reflected generalized velocity so that energy is not created.

    The linear law ``V_re = A V_in`` has no energy bound; a soil impact cannot create energy, so
    ``(v_t, v_n, R_b omega)`` after the impact is scaled as a whole (its direction in the reflected
    plane is kept) until ``0.5 m |v_re|^2 + 0.5 I omega_re^2 <= 0.5 m |v|^2 + 0.5 I |omega|^2``
    with ``I = 2/5 m R_b^2`` (the incident energy counts the whole spin vector). Draws nothing.

    Parameters
    ----------
    V_re : ndarray, shape (m, 3)
        Reflected generalized velocities (v_t, v_n, R_b omega) [m/s].
    v : ndarray, shape (m, 3)
        Incident velocity [m/s].
    omega : ndarray, shape (m, 3)
        Incident angular velocity [rad/s].
    radius : ndarray, shape (m,)
        Boulder radius R_b [m].

    Returns
    -------
    V_capped : ndarray (m, 3)
        Scaled generalized velocities [m/s] (unchanged where no energy is gained).
    capped : ndarray of bool (m,)
        Impacts that were scaled.
    """
    V_re = np.asarray(V_re, float)
    radius = np.asarray(radius, float)
    lim = (v ** 2).sum(1) + 0.4 * radius ** 2 * (omega ** 2).sum(1)      # 2 E_in / m [m^2/s^2]
    e2 = V_re[:, 0] ** 2 + V_re[:, 1] ** 2 + 0.4 * V_re[:, 2] ** 2          # 2 E_re / m
    capped = e2 > lim
    out = V_re.copy()
    if capped.any():
        out[capped] *= np.sqrt(lim[capped] / e2[capped])[:, None]
    return out, capped


def reflect(v, omega, n, A, radius, delta_deg, rng=None, vn_min: float = 0.0, clamp: bool = True,
            energy_cap: bool = False, capped_out=None):
    """Apply the 2D operator in the incident plane and rebuild the 3D state.

    Parameters
    ----------
    v : ndarray, shape (m, 3)
        Incident velocity [m/s].
    omega : ndarray, shape (m, 3)
        Incident angular velocity [rad/s]; only its component along
        ``w = t x n`` is used (rotation axis perpendicular to the incident plane).
    n : ndarray, shape (m, 3)
        Unit upward normal [-].
    A : ndarray, shape (m, 3, 3)
        Operators [-].
    radius : ndarray, shape (m,)
        Boulder radius R_b [m].
    delta_deg : ndarray, shape (m,)
        Deviation magnitudes [deg] (0 for none).
    rng : numpy.random.Generator, optional
        Sense of deviation on flat ground, see :func:`deviate`.
    vn_min : float
        Minimum reflected normal velocity [m/s] ("rolling as small hops"):
        a smaller (or negative) v_n_re is raised to ``vn_min`` and v_t_re
        is scaled down so that the translational speed is not increased.
    clamp : bool
        See :func:`deviate`.
    energy_cap : bool
        Scale ``A V_in`` with :func:`cap_energy` (before the ``vn_min`` rule, which never adds
        energy) so that the impact creates no energy. Off (default here) = the paper's law;
        :func:`rockpipe.trajectory.engine.simulate` turns it on by default.
    capped_out : ndarray of bool (m,), optional
        Filled with the impacts that were capped.

    Returns
    -------
    v_re : ndarray (m, 3)
        Reflected velocity [m/s].
    omega_re : ndarray (m, 3)
        Reflected angular velocity [rad/s], along the reflected-plane axis.
    V_in, V_re : ndarray (m, 3)
        2D generalised velocities (v_t, v_n, R_b omega) [m/s].
    rolled : ndarray of bool (m,)
        Impacts where the minimum hop was applied.
    """
    t, vt, vn = incident_frame(v, n)
    w = np.cross(t, n)
    V_in = np.column_stack([vt, vn, radius * np.einsum("ij,ij->i", omega, w)])
    V_re = np.einsum("nij,nj->ni", A, V_in)
    if energy_cap:
        V_re, capped = cap_energy(V_re, v, omega, radius)
        if capped_out is not None:
            capped_out[...] = capped
    elif capped_out is not None:
        capped_out[...] = False
    rolled = V_re[:, 1] < vn_min
    if vn_min > 0 and rolled.any():
        s2 = V_re[rolled, 0] ** 2 + V_re[rolled, 1] ** 2
        vn_new = np.minimum(vn_min, np.sqrt(s2))
        scale = np.sqrt(np.maximum(s2 - vn_new ** 2, 0.0)) / np.maximum(np.abs(V_re[rolled, 0]), 1e-300)
        V_re[rolled, 0] *= np.where(np.abs(V_re[rolled, 0]) > 0, scale, 0.0)
        V_re[rolled, 1] = vn_new
    t_re = deviate(t, n, delta_deg, rng, clamp) if np.any(delta_deg) else t
    w_re = np.cross(t_re, n)
    v_re = V_re[:, 0:1] * t_re + V_re[:, 1:2] * n
    omega_re = (V_re[:, 2] / radius)[:, None] * w_re
    return v_re, omega_re, V_in, V_re, rolled
