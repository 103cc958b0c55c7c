"""Model comparison (PSIS-LOO) and the simplified-formulation check.

Same unit for both models
-------------------------
The stored log-likelihoods are not directly comparable:

* the sufficient-statistics programs store ``log_lik_point`` (one value per
  impact *point*, all 3 components of V_re: v_x, v_y and R_b omega);
* ``hierarchical_impacts`` and ``classical`` store one value per *impact*;
* ``classical`` models only the translational components (v_x, v_y), the
  hierarchical model all three.

LOO must compare the predictive density of the *same* observations, so
:func:`compare_models` uses, for both models, the per-point log-likelihood
of the translational components (``components=("vx", "vy")``, the default):

* classical: the stored per-impact ``log_lik`` summed by point (exact:
  impacts are conditionally independent given the point's R_t, R_n);
* hierarchical: ``sum_k log N((V_re_k)_c | (A_p V_in_k)_c, Sigma_cc)`` per
  point and draw, computed from the posterior ``A`` and ``Sigma`` (the
  marginal of the fitted Gaussian on the components ``c``). With all three
  components this equals the stored ``log_lik_point`` (checked in the tests).

The unit is leave-one-*point*-out: the hierarchical model's A_p is a
per-point parameter, so per-impact LOO would only measure the residual
noise given A_p, not the prediction of a new point.

Conditional or marginal (``method``)
------------------------------------
``method="conditional"`` uses the log-likelihood *given* the draw's
per-point effects (A_p; R_t, R_n) -- the stored values, summed by point as
above. Leaving a point out then removes all the data on its own A_p, and
PSIS fails: on 20 points x 25 impacts almost every point had Pareto k > 0.7
(k up to 1.6), so the elpd values are unreliable (the ranking was still
right, by ~800 log units). ``method="marginal"`` (the default) integrates
the per-point effect out analytically, per draw of the population
parameters (the predictive density of a *new* point, which is what LOO
should estimate):

* hierarchical, rows ``c`` of A: ``vec(A_p[c, :]) ~ N(M, S)`` (the entries
  of ``M_a``, ``Sigma_a``), ``y_k = (I (x) x_k') a + e_k``, ``e_k ~ N(0, Sigma_cc)``::

      P = S^-1 + Sigma_cc^-1 (x) S_xx,   b = vec(Sigma_cc^-1 S_yx) + S^-1 M
      log p(y_p) = -1/2 [m n log 2 pi + n log|Sigma_cc| + log|S| + log|P|
                         + tr(Sigma_cc^-1 S_yy) + M' S^-1 M - b' P^-1 b]

  (Woodbury identity and matrix-determinant lemma, from the per-point
  sufficient statistics; row-major vec as in the Stan programs);
* classical, per component: ``y ~ N(mu x, s^2 I + sigma^2 x x')``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..errors import InputError
from .fit import COMPONENTS

#: Threshold of the paper for the simplified formulation (Sigma dropped).
SIMPLIFIED_R_THRESHOLD = 0.85


def pointwise_log_lik(idata, components=("vx", "vy"), method: str = "marginal"):
    """Per-point log-likelihood (chain, draw, point) of ``components``, as a DataArray.

    Works for fits of the ``hierarchical``, ``hierarchical_impacts`` and
    ``classical`` models; ``method`` is ``"marginal"`` (per-point effects
    integrated out) or ``"conditional"`` (see the module docstring).
    """
    import xarray as xr

    comps = [str(c) for c in components]
    bad = [c for c in comps if c not in COMPONENTS]
    if bad or not comps or len(set(comps)) != len(comps):
        raise InputError("components", components, f"distinct names among {COMPONENTS}")
    if method not in ("marginal", "conditional"):
        raise InputError("method", method, "'marginal' or 'conditional'")
    post = idata.posterior
    pidx = idata.constant_data["point_index"].values.astype(int)
    points = idata.constant_data["n_impacts"]["point"].values
    P = len(points)
    if "R_t" in post and set(comps) != {"vx", "vy"}:
        raise InputError("components", components, "('vx', 'vy'): the classical model has no rotation")
    if method == "marginal":
        out = _marginal(idata, comps, pidx, P)
    elif "R_t" in post:                                   # classical
        ll = idata.log_likelihood["V_re"].transpose("chain", "draw", "impact").values
        out = np.zeros(ll.shape[:2] + (P,))
        np.add.at(out, (slice(None), slice(None), pidx), ll)
    elif "A" in post:
        ci = [COMPONENTS.index(c) for c in comps]
        A = post["A"].transpose("chain", "draw", "point", "row", "col").values
        Sig = post["Sigma"].transpose("chain", "draw", "component", "component2").values[..., ci, :][..., :, ci]
        x = idata.constant_data["V_in"].transpose("impact", "component").values
        y = idata.observed_data["V_re"].transpose("impact", "component").values
        L = np.linalg.cholesky(Sig)                                         # (C, D, m, m)
        logdet = 2 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(-1)    # (C, D)
        m = len(ci)
        C, D = A.shape[:2]
        out = np.zeros((C, D, P))
        for p in range(P):
            rows = pidx == p
            if not rows.any():
                continue
            fitted = np.einsum("cdij,nj->cdni", A[:, :, p][:, :, ci, :], x[rows])     # (C, D, n, m)
            resid = y[rows][:, ci][None, None] - fitted
            z = np.linalg.solve(L[:, :, None], resid[..., None])[..., 0]              # L^-1 r
            n = int(rows.sum())
            out[:, :, p] = -0.5 * n * (m * np.log(2 * np.pi) + logdet) - 0.5 * (z ** 2).sum((-1, -2))
    else:
        raise InputError("idata", "neither A nor R_t in the posterior", "a fit of rockpipe.bouncing")
    return xr.DataArray(out, dims=("chain", "draw", "point"),
                        coords={"chain": post["chain"].values, "draw": post["draw"].values, "point": points},
                        name="V_re")


def _marginal(idata, comps, pidx, P) -> np.ndarray:
    """Per-point log-likelihood with the per-point effect integrated out: (chain, draw, point)."""
    post = idata.posterior
    x = idata.constant_data["V_in"].transpose("impact", "component").values
    y = idata.observed_data["V_re"].transpose("impact", "component").values
    n = np.bincount(pidx, minlength=P)
    if "R_t" in post:
        out = 0.0
        for comp, R, mu, tau, s in (("vx", "R_t", "mu_t", "sigma_t", "s_x"), ("vy", "R_n", "mu_n", "sigma_n", "s_y")):
            i = COMPONENTS.index(comp)
            xx = np.bincount(pidx, x[:, i] ** 2, P)
            xy = np.bincount(pidx, x[:, i] * y[:, i], P)
            yy = np.bincount(pidx, y[:, i] ** 2, P)
            m, t2, s2 = (post[v].transpose("chain", "draw").values[..., None] for v in (mu, tau, s))
            t2, s2 = t2 ** 2, s2 ** 2
            rr = yy - 2 * m * xy + m ** 2 * xx                 # r'r with r = y - mu x
            xr_ = xy - m * xx                                  # x'r
            denom = s2 + t2 * xx
            quad = (rr - t2 * xr_ ** 2 / denom) / s2
            logdet = n * np.log(s2) + np.log1p(t2 * xx / s2)
            out = out + -0.5 * (n * np.log(2 * np.pi) + logdet + quad)
        return out
    ci = [COMPONENTS.index(c) for c in comps]
    m = len(ci)
    coef = [3 * r + c for r in ci for c in range(3)]          # row-major entries of rows ci of A
    S_xx = np.zeros((P, 3, 3))
    S_yx = np.zeros((P, 3, 3))
    S_yy = np.zeros((P, 3, 3))
    np.add.at(S_xx, pidx, x[:, :, None] * x[:, None, :])
    np.add.at(S_yx, pidx, y[:, :, None] * x[:, None, :])
    np.add.at(S_yy, pidx, y[:, :, None] * y[:, None, :])
    S_yx, S_yy = S_yx[:, ci, :], S_yy[:, ci][:, :, ci]
    from .simulate import COEFFICIENTS
    names = [COEFFICIENTS[k] for k in coef]
    M = post["M_a"].sel(coefficient=names).transpose("chain", "draw", "coefficient").values
    Sa = post["Sigma_a"].sel(coefficient=names, coefficient2=names).transpose(
        "chain", "draw", "coefficient", "coefficient2").values
    Sig = post["Sigma"].sel(component=list(comps), component2=list(comps)).transpose(
        "chain", "draw", "component", "component2").values
    Sig_inv = np.linalg.inv(Sig)
    Sa_inv = np.linalg.inv(Sa)
    _, logdet_sig = np.linalg.slogdet(Sig)
    _, logdet_sa = np.linalg.slogdet(Sa)
    prior_b = np.einsum("cdij,cdj->cdi", Sa_inv, M)
    prior_q = np.einsum("cdi,cdi->cd", M, prior_b)
    C, D = M.shape[:2]
    out = np.empty((C, D, P))
    for p in range(P):
        prec = Sa_inv + np.einsum("cdij,kl->cdikjl", Sig_inv, S_xx[p]).reshape(C, D, 3 * m, 3 * m)
        b = np.einsum("cdij,jk->cdik", Sig_inv, S_yx[p]).reshape(C, D, 3 * m) + prior_b
        L = np.linalg.cholesky(prec)
        z = np.linalg.solve(L, b[..., None])[..., 0]
        logdet_p = 2 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(-1)
        tr = np.einsum("cdij,ji->cd", Sig_inv, S_yy[p])
        out[:, :, p] = -0.5 * (m * n[p] * np.log(2 * np.pi) + n[p] * logdet_sig + logdet_sa + logdet_p
                               + tr + prior_q - (z ** 2).sum(-1))
    return out


def _with_log_lik(idata, components, method):
    import arviz as az
    ll = pointwise_log_lik(idata, components, method)
    return az.InferenceData(posterior=idata.posterior, log_likelihood=ll.to_dataset(name="V_re"))


def compare_models(models: dict, components=("vx", "vy"), *, method: str = "marginal",
                   scale: str = "log") -> pd.DataFrame:
    """PSIS-LOO comparison (leave-one-point-out) of fitted models.

    Parameters
    ----------
    models : dict
        ``{name: InferenceData}``, e.g. ``{"hierarchical": h, "classical": c}``,
        fitted to the same impacts (checked: same points and observations).
    components : sequence of str
        Components of V_re the predictive density is evaluated on.
    method : {"marginal", "conditional"}
        Per-point effects integrated out (default) or conditioned on (see
        the module docstring: PSIS is unreliable for "conditional").

    Returns
    -------
    DataFrame
        :func:`arviz.compare` table (``elpd_loo``, ``p_loo``, ``elpd_diff``,
        ``dse``, ``weight``, ...) plus ``n_points``, ``max_pareto_k`` and
        ``n_bad_k`` (Pareto k > 0.7). Rows best first.
    """
    import warnings

    import arviz as az

    if len(models) < 2:
        raise InputError("models", list(models), "at least two fits to compare")
    ref = None
    for name, idata in models.items():
        key = (tuple(map(str, idata.constant_data["n_impacts"]["point"].values)),
               np.asarray(idata.observed_data["V_re"].values))
        if ref is None:
            ref = (name, key)
        elif key[0] != ref[1][0] or key[1].shape != ref[1][1].shape or not np.allclose(key[1], ref[1][1]):
            raise InputError("models", name, f"a fit to the same impacts as {ref[0]!r}")
    prepared = {name: _with_log_lik(idata, components, method) for name, idata in models.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)   # Pareto-k warnings: reported in the table
        table = az.compare(prepared, ic="loo", scale=scale)
        for name, idata in prepared.items():
            loo = az.loo(idata, pointwise=True, scale=scale)
            k = np.asarray(loo.pareto_k)
            table.loc[name, "n_points"] = len(k)
            table.loc[name, "max_pareto_k"] = float(np.max(k))
            table.loc[name, "n_bad_k"] = int((k > 0.7).sum())
    table.attrs["components"] = list(components)
    table.attrs["method"] = method
    table.attrs["unit"] = "impact point (leave-one-point-out)"
    return table


def simplified_check(idata, threshold: float = SIMPLIFIED_R_THRESHOLD, method: str = "bayes") -> pd.DataFrame:
    """Is the simplified formulation (Sigma dropped, eq. 11) acceptable?

    Per component of V_re: the posterior-mean R of each point
    (:func:`rockpipe.bouncing.r_coefficient.r_coefficient`), summarised by
    ``median_R``, ``min_R`` (over points), ``share_above`` (points with
    R > ``threshold``) and ``ok`` (``median_R > threshold``). The table's
    ``attrs["ok"]`` is True when every component is ok (the paper: R > 85 %).
    """
    from .r_coefficient import r_coefficient

    r = r_coefficient(idata, method).mean(("chain", "draw"))          # (point, component)
    rows = []
    for comp in r["component"].values:
        v = r.sel(component=comp).values
        v = v[np.isfinite(v)]
        rows.append({"component": str(comp), "median_R": float(np.median(v)) if len(v) else np.nan,
                     "min_R": float(v.min()) if len(v) else np.nan,
                     "share_above": float((v > threshold).mean()) if len(v) else np.nan,
                     "ok": bool(len(v) and np.median(v) > threshold)})
    table = pd.DataFrame(rows).set_index("component")
    table.attrs.update({"threshold": threshold, "method": method, "ok": bool(table["ok"].all())})
    return table
