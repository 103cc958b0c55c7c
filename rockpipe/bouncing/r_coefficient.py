"""The R coefficient of the stochastic bouncing model (section 3.2).

For impact point p and component i of V_re, R is the share of the
variability of the reflected velocity explained by A_p V_in ("similar to the
R^2 statistic"). Per posterior draw s, over the impacts k of point p::

    fitted_k = (A_p^s V_in_k)_i,   residual_k = V_re_k,i - fitted_k
    R = var_k(fitted) / (var_k(fitted) + var_k(residual))      (method="bayes")
    R = 1 - var_k(residual) / var_k(V_re_i)                    (method="classical")

"bayes" is the Bayesian R^2 of Gelman, Goodrich, Gabry & Vehtari (2019,
The American Statistician 73:307), always in [0, 1]; "classical" is the
usual 1 - SS_res / SS_tot, which can be negative for a poor draw. Both
need at least 2 impacts per point (NaN otherwise).
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from ..errors import InputError


def r_coefficient(idata, method: str = "bayes") -> xr.DataArray:
    """R per draw, point and component: DataArray (chain, draw, point, component).

    ``idata`` is a hierarchical fit from
    :func:`rockpipe.bouncing.fit.fit_bouncing_model` (it carries the
    impacts in ``constant_data`` / ``observed_data``).
    """
    if method not in ("bayes", "classical"):
        raise InputError("method", method, "'bayes' or 'classical'")
    if "A" not in idata.posterior:
        raise InputError("idata", "no variable A", "a fit of the hierarchical model")
    A = idata.posterior["A"].transpose("chain", "draw", "point", "row", "col").values
    x = idata.constant_data["V_in"].values                      # (N, 3)
    y = idata.observed_data["V_re"].values                      # (N, 3)
    pidx = idata.constant_data["point_index"].values.astype(int)
    C, D, P = A.shape[:3]
    out = np.full((C, D, P, 3), np.nan)
    for p in range(P):
        rows = pidx == p
        if rows.sum() < 2:
            continue
        xp, yp = x[rows], y[rows]                               # (n, 3)
        fitted = np.einsum("cdij,nj->cdni", A[:, :, p], xp)      # (C, D, n, 3)
        resid = yp[None, None] - fitted
        v_fit = fitted.var(axis=2, ddof=1)
        v_res = resid.var(axis=2, ddof=1)
        if method == "bayes":
            out[:, :, p] = v_fit / (v_fit + v_res)
        else:
            out[:, :, p] = 1.0 - v_res / yp.var(axis=0, ddof=1)[None, None]
    post = idata.posterior
    return xr.DataArray(out, dims=("chain", "draw", "point", "component"),
                        coords={"chain": post["chain"].values, "draw": post["draw"].values,
                                "point": post["point"].values,
                                "component": idata.observed_data["component"].values},
                        name="R", attrs={"method": method})


def r_summary(idata, method: str = "bayes", prob: float = 0.9):
    """Posterior mean and central ``prob`` interval of R: DataFrame (point, component)."""
    r = r_coefficient(idata, method)
    lo, hi = (1 - prob) / 2, 1 - (1 - prob) / 2
    stacked = r.stack(sample=("chain", "draw"))
    df = xr.Dataset({"mean": stacked.mean("sample"),
                     f"q{lo:.3g}": stacked.quantile(lo, dim="sample").drop_vars("quantile"),
                     f"q{hi:.3g}": stacked.quantile(hi, dim="sample").drop_vars("quantile")}).to_dataframe()
    return df
