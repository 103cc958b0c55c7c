"""Fit the stochastic bouncing model to an impact table.

:func:`fit_bouncing_model` validates the table, builds the Stan data, runs
NUTS with the chosen backend, packs the draws into an
:class:`arviz.InferenceData` with named dimensions and provenance, checks
the sampler diagnostics and optionally writes a netCDF file.

Dimensions and coordinates
--------------------------
``point`` (impact point labels), ``row`` / ``col`` (``x``, ``y``, ``w`` of
the 3x3 operator A), ``coefficient`` / ``coefficient2`` (the 9 entries of
vec(A), row-major: a_xx a_xy a_xw a_yx a_yy a_yw a_wx a_wy a_ww),
``component`` / ``component2`` (``vx``, ``vy``, ``Rw`` of V), ``impact``
(used rows of the table, in order).

Choice of parametrisation (``parametrization="auto"``)
------------------------------------------------------
Centred when every point has at least :data:`AUTO_MIN_IMPACTS` (20)
impacts, else non-centred. Reason: the centred form samples A_p directly
and is efficient when the likelihood of each point pins A_p down much more
tightly than the population spread tau_a (then A_p and tau_a are nearly
independent a posteriori). Each row of A_p is a 3-coefficient linear
regression on the n_p impacts of the point; with the spread of incident
conditions of a campaign (Table 2 of the reference) and residuals a few
tenths of the velocity scale, ~20 impacts (about 7 per coefficient) make
the per-point posterior narrower than tau_a. With fewer impacts the
posterior of (tau_a, A_p) becomes a funnel that the centred form samples
badly (divergences), and the non-centred form, A_p = M_a + diag(tau_a) L z_p,
is the better geometry. The rule is a default: if the diagnostics fail,
try the other parametrisation.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from ..checks import check_range
from ..errors import InputError, RockpipeError
from . import data as _data
from . import marginal as _marginal
from .backends import SamplerResult, program_code, run_nuts
from .simulate import COEFFICIENTS

AUTO_MIN_IMPACTS = 20
#: NUTS target acceptance rate per model when the caller gives none. The
#: marginal model's posterior has a thin tail towards tau_a -> 0 for the
#: poorly identified (spin) coefficients of a small campaign; at 0.9 the
#: demo's reduced fit (10 points x 27 impacts, 4 x (500 + 1000)) had 1-2
#: divergences in 2 of 10 NUTS seeds (0.95: 1 of 10), at 0.99 none in 10,
#: for about twice the sampling time (docs/bouncing.md, "Divergences").
DEFAULT_ADAPT_DELTA = {"marginal": 0.99}
ADAPT_DELTA = 0.9
MODELS = ("hierarchical", "hierarchical_impacts", "classical", "marginal")
PARAMETRIZATIONS = ("centred", "non_centred", "auto")
ROWS = ("x", "y", "w")
COMPONENTS = ("vx", "vy", "Rw")
#: Variables whose R-hat and ESS are checked, per model.
DIAGNOSTIC_VARS = {
    "hierarchical": ("M_a", "tau_a", "sigma", "Omega_a", "Omega", "A"),
    "hierarchical_impacts": ("M_a", "tau_a", "sigma", "Omega_a", "Omega", "A"),
    "marginal": ("M_a", "tau_a", "sigma", "Omega_a", "Omega", "A"),
    "classical": ("mu_t", "mu_n", "sigma_t", "sigma_n", "s_x", "s_y", "R_t", "R_n"),
}


class ConvergenceError(RockpipeError):
    """The sampler diagnostics failed; ``.idata`` holds the fit, ``.report`` the details."""

    def __init__(self, message: str, idata=None, report: dict | None = None):
        super().__init__(message)
        self.idata = idata
        self.report = report or {}


def choose_parametrization(counts: np.ndarray, parametrization: str = "auto",
                           min_impacts: int = AUTO_MIN_IMPACTS) -> tuple[str, str]:
    """Resolve ``parametrization`` -> (``"centred"`` or ``"non_centred"``, reason)."""
    if parametrization not in PARAMETRIZATIONS:
        raise InputError("parametrization", parametrization, "'centred', 'non_centred' or 'auto'")
    if parametrization != "auto":
        return parametrization, "chosen by the caller"
    n_min = int(np.min(counts))
    if n_min >= min_impacts:
        return "centred", f"auto: min impacts per point {n_min} >= {min_impacts}"
    return "non_centred", f"auto: min impacts per point {n_min} < {min_impacts}"


def fit_bouncing_model(table: pd.DataFrame, model: str = "hierarchical", parametrization: str = "auto",
                       chains: int = 4, warmup: int = 500, draws: int = 500, seed: int = 1,
                       backend: str = "auto", *, config_id: str | None = None,
                       priors: _data.Priors | None = None, max_treedepth: int = 10,
                       adapt_delta: float | None = None, max_rhat: float = 1.01, min_ess: float = 400,
                       max_divergences: int = 0, max_treedepth_fraction: float = 0.01,
                       min_bfmi: float = 0.3, on_failure: str = "raise",
                       output: str | Path | None = None, marginal_A: str = "numpy",
                       init: list | None = None, impact_log_lik: bool = True):
    """Fit a bouncing model to the ``status == "ok"`` impacts of ``table``.

    Parameters
    ----------
    table : DataFrame
        Impact database (see :mod:`rockpipe.bouncing.data`).
    model : {"hierarchical", "hierarchical_impacts", "classical", "marginal"}
        ``hierarchical``: the stochastic bouncing model with sufficient
        statistics (fast); ``hierarchical_impacts``: the same model with the
        per-impact likelihood (slower; adds per-impact ``log_likelihood``);
        ``classical``: random R_t, R_n per point (eq. 12);
        ``marginal``: the hierarchical model with every A_p integrated out
        in closed form (``hierarchical_marginal.stan``; NUTS samples only
        M_a, Sigma_a, Sigma; A_p drawn exactly in generated quantities;
        ``log_likelihood`` is then the per-point *marginal* log-likelihood
        log p(y_p | M_a, Sigma_a, Sigma)). Fastest; no parametrization.
    parametrization : {"centred", "non_centred", "auto"}
        Hierarchical model only (see the module docstring for "auto").
        ``hierarchical_impacts`` is centred only; ``marginal`` takes only "auto".
    chains, warmup, draws, seed, max_treedepth, adapt_delta
        NUTS settings (``draws`` per chain). ``adapt_delta`` (target
        acceptance rate, in (0, 1)): None takes the model's default,
        :data:`DEFAULT_ADAPT_DELTA` (0.99 for ``marginal``), else
        :data:`ADAPT_DELTA` (0.9); recorded in ``attrs["adapt_delta"]``.
    backend : {"auto", "pystan", "cmdstanpy"}
    max_rhat, min_ess, max_divergences, max_treedepth_fraction, min_bfmi
        Diagnostic thresholds: rank-normalised split R-hat, bulk and tail
        ESS, number of divergent transitions, share of draws at the maximum
        tree depth, E-BFMI per chain.
    on_failure : {"raise", "warn", "ignore"}
        What to do when a diagnostic fails: raise :class:`ConvergenceError`
        (after writing ``output``), warn, or nothing. The outcome is stored
        in ``idata.attrs["diagnostics"]`` in every case.
    output : path, optional
        Write the InferenceData there (netCDF, h5netcdf engine).
    marginal_A : {"numpy", "stan"}
        Marginal model only: where the exact conditional draws of A_p (and
        the per-point marginal log-likelihood) are made -- in numpy after
        sampling (:mod:`rockpipe.bouncing.marginal`, seed ``[seed, 10]``,
        default: PyStan decodes the 10 P values per draw of the Stan version
        more slowly than it samples) or in the program's generated quantities.
    init : list of dict, optional
        Initial values, one dict per chain (constrained values by parameter
        name, e.g. from an earlier fit); default: Stan's random inits.
        Recorded in ``attrs["init"]`` ("random" or "given").
    impact_log_lik : bool
        ``hierarchical_impacts`` only: write the per-impact log-likelihood
        (the ``log_likelihood`` group, for LOO). ``False`` skips it (data
        ``compute_log_lik = 0``): N values per draw cost PyStan more to
        decode than the sampling (the benchmark uses that).

    Returns
    -------
    arviz.InferenceData
    """
    if model not in MODELS:
        raise InputError("model", model, " or ".join(repr(m) for m in MODELS))
    if on_failure not in ("raise", "warn", "ignore"):
        raise InputError("on_failure", on_failure, "'raise', 'warn' or 'ignore'")
    for name, value in (("chains", chains), ("warmup", warmup), ("draws", draws)):
        check_range(name, value, 1, integer=True)
    if adapt_delta is None:
        adapt_delta = DEFAULT_ADAPT_DELTA.get(model, ADAPT_DELTA)
    check_range("adapt_delta", adapt_delta, 0.0, 1.0, low_open=True, high_open=True,
                note="or None for the model's default")
    imp = _data.select_impacts(table, config_id=config_id)
    priors = priors or _data.Priors()
    if model == "hierarchical":
        param, reason = choose_parametrization(imp.counts, parametrization)
        program = "hierarchical_suffstat" if param == "centred" else "hierarchical_suffstat_nc"
        stan_data = _data.suffstat_data(imp, priors)
    elif model == "hierarchical_impacts":
        if parametrization == "non_centred":
            raise InputError("parametrization", parametrization, "'centred' or 'auto' for hierarchical_impacts")
        param, reason, program = "centred", "per-impact program is centred only", "hierarchical_impacts"
        stan_data = {**_data.impacts_data(imp, priors), "compute_log_lik": int(bool(impact_log_lik))}
    elif model == "marginal":
        if parametrization != "auto":
            raise InputError("parametrization", parametrization, "'auto' for the marginal model (A_p integrated out)")
        if marginal_A not in ("numpy", "stan"):
            raise InputError("marginal_A", marginal_A, "'numpy' or 'stan'")
        param, reason, program = "marginal", "A_p integrated out analytically", "hierarchical_marginal"
        stan_data = _data.marginal_data(imp, priors, generate_A=marginal_A == "stan")
    else:
        param, reason, program = "centred", "classical program is centred only", "classical"
        stan_data = _data.classical_data(imp)

    result = run_nuts(program, stan_data, chains=chains, warmup=warmup, draws=draws, seed=seed,
                      max_treedepth=max_treedepth, adapt_delta=adapt_delta, backend=backend, init=init)
    a_draw_s = None
    if model == "marginal" and not stan_data["generate_A"]:
        t0 = time.perf_counter()
        _draw_marginal_A(result, stan_data, seed)
        a_draw_s = time.perf_counter() - t0
    idata = to_inference_data(result, imp, model)
    code = program_code(program)
    prior_data = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in stan_data.items()
                  if k.endswith("_sd") or k.startswith("lkj") or k.endswith("prior_mean")}
    from .. import __version__ as rockpipe_version
    idata.attrs.update({
        "model": model, "stan_program": f"{program}.stan",
        "stan_program_sha256": hashlib.sha256(code.encode()).hexdigest(),
        "parametrization": param, "parametrization_reason": reason,
        "database_sha256": imp.digest(), "config_id": imp.config_id or "",
        "n_points": imp.n_points, "n_impacts": int(len(imp.x)),
        "seed": int(seed), "chains": int(chains), "warmup": int(warmup), "draws": int(draws),
        "max_treedepth": int(max_treedepth), "adapt_delta": float(adapt_delta),
        "backend": result.backend, "backend_version": result.backend_version,
        "stan_version": result.stan_version, "rockpipe_version": str(rockpipe_version),
        "priors": json.dumps(prior_data), "build_seconds": float(result.timings.get("build_s", np.nan)),
        "sampling_seconds": float(result.timings.get("sample_s", np.nan)),
        "created_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "init": "random" if init is None else "given",
    })
    if model == "marginal":
        idata.attrs["A_draws"] = "numpy" if a_draw_s is not None else "stan"
        if a_draw_s is not None:
            idata.attrs["A_draw_seconds"] = float(a_draw_s)
            idata.attrs["A_draw_seed"] = json.dumps([int(seed), _marginal.RNG_STREAM])
    report = check_diagnostics(idata, DIAGNOSTIC_VARS[model], max_rhat=max_rhat, min_ess=min_ess,
                               max_divergences=max_divergences, max_treedepth=max_treedepth,
                               max_treedepth_fraction=max_treedepth_fraction, min_bfmi=min_bfmi)
    idata.attrs["diagnostics"] = json.dumps(report)
    idata.attrs["diagnostics_ok"] = int(report["ok"])
    if output is not None:
        save(idata, output)
    if not report["ok"] and on_failure != "ignore":
        message = format_failure(report, param if model == "hierarchical" else None)
        if on_failure == "raise":
            raise ConvergenceError(message, idata=idata, report=report)
        warnings.warn(message, RuntimeWarning, stacklevel=2)
    return idata


def save(idata, path: str | Path) -> Path:
    """Write ``idata`` to netCDF (h5netcdf engine)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    idata.to_netcdf(str(path))
    return path


def load(path: str | Path):
    """Read an InferenceData written by :func:`save`."""
    import arviz as az
    return az.from_netcdf(str(path))


# ------------------------------------------------------------------ packing

def _draw_marginal_A(result: SamplerResult, stan_data: dict, seed: int) -> None:
    """Add the exact conditional draws ``a`` and ``log_lik_point`` to ``result.draws`` (numpy)."""
    d = result.draws
    chains, draws = d["M_a"].shape[:2]
    flat = {k: d[k].reshape(chains * draws, *d[k].shape[2:]) for k in ("M_a", "tau_a", "L_a", "sigma", "L_e")}
    rng = np.random.default_rng([int(seed), _marginal.RNG_STREAM])
    a, ll = _marginal.conditional_draws(flat["M_a"], flat["tau_a"], flat["L_a"], flat["sigma"], flat["L_e"],
                                        np.asarray(stan_data["S_xx"]), np.asarray(stan_data["S_yx"]),
                                        np.asarray(stan_data["S_yy"]), np.asarray(stan_data["n"]),
                                        np.asarray(stan_data["design"]), rng)
    d["a"] = a.reshape(chains, draws, *a.shape[1:])
    d["log_lik_point"] = ll.reshape(chains, draws, -1)


def to_inference_data(result: SamplerResult, imp: _data.Impacts, model: str):
    """Draws -> InferenceData with named dims and the observed data."""
    import arviz as az

    # zero-size generated quantities (log_lik with compute_log_lik = 0, a with generate_A = 0)
    d = {k: v for k, v in result.draws.items() if v.size}
    coords = {"point": list(imp.point_labels), "row": list(ROWS), "col": list(ROWS),
              "coefficient": list(COEFFICIENTS), "coefficient2": list(COEFFICIENTS),
              "component": list(COMPONENTS), "component2": list(COMPONENTS),
              "impact": np.arange(len(imp.x))}
    posterior, dims, log_lik = {}, {}, {}
    if model in ("hierarchical", "hierarchical_impacts", "marginal") and "Sigma_a" not in d:
        d = {**d, **_marginal.covariances(d["tau_a"], d["L_a"], d["sigma"], d["L_e"])}
    if model in ("hierarchical", "hierarchical_impacts", "marginal"):
        posterior["M_a"] = d["M_a"]
        posterior["M_A"] = d["M_a"].reshape(*d["M_a"].shape[:2], 3, 3)      # row-major
        posterior["tau_a"] = d["tau_a"]
        posterior["Sigma_a"] = d["Sigma_a"]
        posterior["Omega_a"] = d["Omega_a"]
        posterior["A"] = d["a"].reshape(*d["a"].shape[:3], 3, 3)             # (chain, draw, point, row, col)
        posterior["sigma"] = d["sigma"]
        posterior["Sigma"] = d["Sigma"]
        posterior["Omega"] = d["Omega"]
        dims.update({"M_a": ["coefficient"], "M_A": ["row", "col"], "tau_a": ["coefficient"],
                     "Sigma_a": ["coefficient", "coefficient2"], "Omega_a": ["coefficient", "coefficient2"],
                     "A": ["point", "row", "col"], "sigma": ["component"],
                     "Sigma": ["component", "component2"], "Omega": ["component", "component2"]})
        if "log_lik_point" in d:
            log_lik["V_re"] = d["log_lik_point"]
        if "log_lik" in d:
            log_lik["V_re"] = d["log_lik"]
    else:
        for name in ("mu_t", "mu_n", "sigma_t", "sigma_n", "s_x", "s_y"):
            posterior[name] = d[name]
        posterior["R_t"] = d["R_t"]
        posterior["R_n"] = d["R_n"]
        dims.update({"R_t": ["point"], "R_n": ["point"]})
        log_lik["V_re"] = d["log_lik"]
    ll_dims = {}
    if log_lik:
        ll_dims["V_re"] = ["point"] if "log_lik_point" in d and model in ("hierarchical", "marginal") else ["impact"]
    observed = {"V_re": imp.y}
    constant = {"V_in": imp.x, "point_of_impact": np.asarray(imp.point_labels)[imp.point_index],
                "point_index": imp.point_index, "n_impacts": imp.counts}
    data_dims = {"V_re": ["impact", "component"], "V_in": ["impact", "component"],
                 "point_of_impact": ["impact"], "point_index": ["impact"], "n_impacts": ["point"]}
    all_dims = {**{k: v for k, v in dims.items() if k in posterior}, **data_dims}
    idata = az.from_dict(posterior=posterior, sample_stats=result.stats, observed_data=observed,
                         constant_data=constant, coords=coords, dims=all_dims)
    if log_lik:
        ll = az.from_dict(log_likelihood=log_lik, coords=coords, dims=ll_dims)
        idata.extend(ll)
    if imp.sample_ids is not None:
        idata.constant_data = idata.constant_data.assign_coords(sample_id=("point", list(imp.sample_ids)))
    for group in idata.groups():
        ds = getattr(idata, group)
        for key in list(ds.attrs):     # drop arviz' defaults that repeat what we store at the top
            if key in ("inference_library", "inference_library_version"):
                del ds.attrs[key]
    return idata


# -------------------------------------------------------------- diagnostics

def check_diagnostics(idata, var_names, *, max_rhat: float = 1.01, min_ess: float = 400,
                      max_divergences: int = 0, max_treedepth: int = 10,
                      max_treedepth_fraction: float = 0.01, min_bfmi: float = 0.3) -> dict:
    """R-hat, bulk/tail ESS, divergences, tree depth and E-BFMI -> report dict."""
    import arviz as az

    var_names = [v for v in var_names if v in idata.posterior]
    report: dict = {"thresholds": {"max_rhat": max_rhat, "min_ess": min_ess, "max_divergences": max_divergences,
                                   "max_treedepth_fraction": max_treedepth_fraction, "min_bfmi": min_bfmi},
                    "failures": []}
    n_chains = idata.posterior.sizes["chain"]
    checks = []
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        # constant entries (correlation diagonals) make arviz divide by zero
        warnings.simplefilter("ignore", RuntimeWarning)
        _diagnostic_tables(idata, var_names, n_chains, max_rhat, min_ess, report, checks)
    for label, ds, bad_fn, kind in checks:
        worst_all, bad_entries = None, []
        for name in var_names:
            arr = ds[name]
            values = np.atleast_1d(np.asarray(arr.values, dtype=float))
            if name in _SYMMETRIC:            # check each entry of a symmetric matrix once
                keep = np.tril(np.ones(values.shape[-2:], dtype=bool), k=_SYMMETRIC[name])
                values = np.where(keep, values, np.nan)
            finite = np.isfinite(values)      # constant entries (correlation diagonal) give NaN
            if not finite.any():
                continue
            w = np.nanmax(values) if kind == "max" else np.nanmin(values)
            worst_all = w if worst_all is None else (max(worst_all, w) if kind == "max" else min(worst_all, w))
            bad = finite & bad_fn(np.where(finite, values, 0 if kind == "max" else np.inf))
            for idx in zip(*np.nonzero(bad)):
                sel = {dim: arr[dim].values[i].item() for dim, i in zip(arr.dims, idx)} if arr.ndim else {}
                bad_entries.append((float(values[idx]), name, sel))
        report[label] = None if worst_all is None else float(worst_all)
        if bad_entries:
            bad_entries.sort(key=lambda t: -t[0] if kind == "max" else t[0])
            shown = ", ".join(f"{n}{_fmt_sel(s)}={v:.4g}" for v, n, s in bad_entries[:5])
            report["failures"].append(f"{label}: {len(bad_entries)} entries beyond the threshold "
                                      f"({'>' if kind == 'max' else '<'} {max_rhat if kind == 'max' else min_ess}); "
                                      f"worst: {shown}")
    stats = idata.sample_stats
    n_div = int(stats["diverging"].sum()) if "diverging" in stats else 0
    report["divergences"] = n_div
    if n_div > max_divergences:
        report["failures"].append(f"{n_div} divergent transitions (allowed {max_divergences})")
    if "tree_depth" in stats:
        frac = float((stats["tree_depth"] >= max_treedepth).mean())
        report["treedepth_saturation"] = frac
        if frac > max_treedepth_fraction:
            report["failures"].append(f"{frac:.1%} of draws hit the maximum tree depth {max_treedepth} "
                                      f"(allowed {max_treedepth_fraction:.1%})")
    if "energy" in stats:
        bfmi = np.atleast_1d(az.bfmi(idata))
        report["bfmi"] = [float(b) for b in bfmi]
        if (bfmi < min_bfmi).any():
            report["failures"].append(f"E-BFMI {np.round(bfmi, 3).tolist()} below {min_bfmi} in some chain")
    report["ok"] = not report["failures"]
    return report


#: Symmetric matrices: only the lower triangle is checked (k=-1 drops the
#: diagonal, which is constant for a correlation matrix).
_SYMMETRIC = {"Omega_a": -1, "Omega": -1, "Sigma_a": 0, "Sigma": 0}


def _diagnostic_tables(idata, var_names, n_chains, max_rhat, min_ess, report, checks):
    import arviz as az
    if n_chains >= 2:
        checks.append(("rhat", az.rhat(idata, var_names=var_names), lambda x: x > max_rhat, "max"))
    else:
        report["failures"].append("R-hat needs at least 2 chains")
    checks.append(("ess_bulk", az.ess(idata, var_names=var_names, method="bulk"), lambda x: x < min_ess, "min"))
    checks.append(("ess_tail", az.ess(idata, var_names=var_names, method="tail"), lambda x: x < min_ess, "min"))


def _fmt_sel(sel: dict) -> str:
    return "[" + ",".join(str(v) for v in sel.values()) + "]" if sel else ""


def format_failure(report: dict, parametrization: str | None) -> str:
    lines = ["The bouncing-model fit did not pass its sampler diagnostics:"]
    lines += [f"  - {f}" for f in report["failures"]]
    hint = "Try more warmup/draws, adapt_delta closer to 1"
    if parametrization is not None:
        other = "non_centred" if parametrization == "centred" else "centred"
        hint += f", or parametrization='{other}'"
    lines.append(hint + "; the fit is in the exception's .idata (and in `output` if given).")
    return "\n".join(lines)
