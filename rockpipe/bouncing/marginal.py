"""Per-point operators of the marginal model, drawn after sampling (numpy).

``stan/hierarchical_marginal.stan`` integrates every A_p out, so NUTS only
samples theta = (M_a, Sigma_a, Sigma). Given a posterior draw of theta,
a_p = vec(A_p) (row-major) has the exact conditional posterior::

    a_p | y_p, theta ~ N(M_a + L B^-1 g, L B^-1 L'),
    L = chol(Sigma_a) = diag(tau_a) L_a,   B = I_9 + L' (Sigma^-1 kron S_xx,p) L,
    g = L' vec(Sigma^-1 (S_yx,p - M_A S_xx,p)),

and the marginal log-likelihood of the point is::

    log p(y_p | theta) = ell_p(M_A) + 1/2 |L_B^-1 g|^2 - sum(log diag L_B),
    ell_p(A) = -n_p/2 (3 log(2 pi) + log|Sigma|) - 1/2 tr(Sigma^-1 (S_yy - A S_yx' - S_yx A' + A S_xx A')),

(derivation in the header of the Stan program, which implements the same
formulas in its generated quantities when ``generate_A = 1``). Drawing here
instead of in Stan is exact as well and avoids PyStan decoding 10 values per
point and draw, which took longer than the sampling itself (measured: 10.3 s
of generated quantities and output for 2 x 1,200 draws of 100 points against
13.8 s for the whole fit; see docs/bouncing.md).

All draws come from ``numpy.random.default_rng([seed, RNG_STREAM])`` in
(chain, draw, point) order: the same seed gives the same A.
"""

from __future__ import annotations

import numpy as np

#: Second word of the numpy seed of the A_p draws (the first is the fit's seed).
RNG_STREAM = 0xA


def covariances(tau_a: np.ndarray, L_a: np.ndarray, sigma: np.ndarray, L_e: np.ndarray) -> dict:
    """Sigma_a, Omega_a, Sigma, Omega from the Cholesky parametrisation (any leading dims)."""
    L_Sa = tau_a[..., :, None] * L_a
    L_S = sigma[..., :, None] * L_e
    mt = lambda x: np.swapaxes(x, -1, -2)  # noqa: E731
    return {"Sigma_a": L_Sa @ mt(L_Sa), "Omega_a": L_a @ mt(L_a), "Sigma": L_S @ mt(L_S), "Omega": L_e @ mt(L_e)}


def _kron3(U: np.ndarray, W: np.ndarray) -> np.ndarray:
    """U kron W for U (c, 3, 3) and W (k, 3, 3) -> (c, k, 9, 9); block (r, s) = U[r, s] W."""
    return np.einsum("crs,kij->ckrisj", U, W).reshape(U.shape[0], W.shape[0], 9, 9)


def conditional_draws(M_a, tau_a, L_a, sigma, L_e, S_xx, S_yx, S_yy, n, design, rng,
                      chunk: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Exact draws of a_p | y_p, theta and the marginal log-likelihood per point.

    Parameters
    ----------
    M_a, tau_a : ndarray (S, 9)
        Posterior draws (flattened chain x draw) [dimensionless].
    L_a : ndarray (S, 9, 9)
        Cholesky factors of corr(vec A).
    sigma : ndarray (S, 3)
        Residual sd's [m/s]; ``L_e`` (S, 3, 3) their correlation factor.
    S_xx, S_yx, S_yy : ndarray (P, 3, 3)
        Per-point sufficient statistics [m^2/s^2].
    n : ndarray (P,)
        Impacts per point.
    design : ndarray (P,)
        1-based design group (points of a group share S_xx: one
        factorisation of B per group).
    rng : numpy.random.Generator

    Returns
    -------
    a : ndarray (S, P, 9)
        vec(A_p), row-major.
    log_lik : ndarray (S, P)
        log p(y_p | M_a, Sigma_a, Sigma) [log density of the 3 n_p velocities].
    """
    S_draws, P = M_a.shape[0], S_xx.shape[0]
    groups, first = np.unique(np.asarray(design), return_index=True)
    group_of = np.searchsorted(groups, design)
    a = np.empty((S_draws, P, 9))
    log_lik = np.empty((S_draws, P))
    eye9 = np.eye(9)
    for lo in range(0, S_draws, chunk):
        sl = slice(lo, min(lo + chunk, S_draws))
        c = sl.stop - sl.start
        L = tau_a[sl, :, None] * L_a[sl]                                   # (c, 9, 9)
        L_S = sigma[sl, :, None] * L_e[sl]
        Sigma = L_S @ np.swapaxes(L_S, -1, -2)
        Sinv = np.linalg.inv(Sigma)
        log_det = 2 * np.log(np.diagonal(L_S, axis1=-2, axis2=-1)).sum(-1)  # (c,)
        B = eye9 + np.einsum("cji,ckjl,clm->ckim", L, _kron3(Sinv, S_xx[first]), L, optimize=True)
        L_B = np.linalg.cholesky(B)                                       # (c, K, 9, 9)
        # B >= I, so L_B is well conditioned: invert it once per group and
        # draw (two products per point instead of two solves per point).
        L_B_inv = np.linalg.inv(L_B)[:, group_of]                         # (c, P, 9, 9)
        log_det_L_B = np.log(np.diagonal(L_B, axis1=-2, axis2=-1)).sum(-1)[:, group_of]
        M_A = M_a[sl].reshape(c, 3, 3)
        R = S_yx[None] - np.einsum("crj,pjk->cprk", M_A, S_xx)            # S_yx - M_A S_xx
        h = np.einsum("crs,cpsk->cprk", Sinv, R).reshape(c, P, 9)           # row-major vec
        g = np.einsum("cji,cpj->cpi", L, h)
        w = (L_B_inv @ g[..., None])[..., 0]                                # L_B^-1 g
        z = rng.standard_normal((c, P, 9))
        u = (np.swapaxes(L_B_inv, -1, -2) @ (w + z)[..., None])[..., 0]     # L_B^-T (w + z)
        a[sl] = M_a[sl, None, :] + np.einsum("cij,cpj->cpi", L, u)
        AyxT = np.einsum("crj,pkj->cprk", M_A, S_yx)                       # M_A S_yx'
        Q = (S_yy[None] - AyxT - np.swapaxes(AyxT, -1, -2)
             + np.einsum("crj,pjk,csk->cprs", M_A, S_xx, M_A))
        ell = -0.5 * n[None] * (3 * np.log(2 * np.pi) + log_det[:, None]) \
            - 0.5 * np.einsum("crs,cprs->cp", Sinv, Q)
        log_lik[sl] = ell + 0.5 * (w ** 2).sum(-1) - log_det_L_B
    return a, log_lik
