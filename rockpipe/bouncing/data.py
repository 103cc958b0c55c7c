"""Stan data from an impact table.

The table is the impact database of a campaign
(:func:`rockpipe.campaign.database.load_database`) or any DataFrame with the
same columns. Only rows with ``status == "ok"`` are used. Impacts are
grouped by impact point: ``(sample_id, point)`` when a ``sample_id`` column
is present (point numbers are per sample), else ``point``.

The generalised velocity is V = (v_x, v_y, R_b omega) = columns
(``vx_in``, ``vy_in``, ``Rw_in``) for the incident and (``vx_re``,
``vy_re``, ``Rw_re``) for the reflected velocity.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..checks import check_each, check_range
from ..errors import InputError

IN_COLUMNS = ("vx_in", "vy_in", "Rw_in")
RE_COLUMNS = ("vx_re", "vy_re", "Rw_re")
REQUIRED = ("point", "status") + IN_COLUMNS + RE_COLUMNS
#: Fewest impact points a hierarchical fit accepts (Sigma_a needs several).
MIN_POINTS = 3


@dataclass
class Impacts:
    """The usable impacts of a table, grouped by point.

    Attributes
    ----------
    x, y : ndarray (N, 3)
        Incident and reflected generalised velocities.
    point_index : ndarray (N,)
        0-based index of the point of each impact.
    point_labels : list
        Label of each point (the ``point`` value, or ``"sample:point"``).
    sample_ids : list or None
        ``sample_id`` of each point.
    config_id : str or None
    row_ids : ndarray (N,)
        Index labels of the used rows in the input table.
    """

    x: np.ndarray
    y: np.ndarray
    point_index: np.ndarray
    point_labels: list
    sample_ids: list | None
    config_id: str | None
    row_ids: np.ndarray

    @property
    def n_points(self) -> int:
        return len(self.point_labels)

    @property
    def counts(self) -> np.ndarray:
        return np.bincount(self.point_index, minlength=self.n_points)

    def digest(self) -> str:
        """SHA-256 of the used data (velocities and point grouping)."""
        h = hashlib.sha256()
        for arr in (np.ascontiguousarray(self.x, dtype="<f8"), np.ascontiguousarray(self.y, dtype="<f8"),
                    np.ascontiguousarray(self.point_index, dtype="<i8")):
            h.update(arr.tobytes())
        h.update(repr([str(p) for p in self.point_labels]).encode())
        return h.hexdigest()


def select_impacts(table: pd.DataFrame, *, config_id: str | None = None,
                   min_points: int = MIN_POINTS) -> Impacts:
    """Validate ``table`` and return its usable impacts.

    Raises
    ------
    InputError
        A required column is missing (the error names it), a used row has a
        NaN or infinite velocity (names the column), the rows mix several
        ``config_id`` and none was chosen, or fewer than ``min_points``
        impact points remain (names ``points``).
    """
    if not isinstance(table, pd.DataFrame):
        raise InputError("table", type(table).__name__, "a pandas DataFrame (the impact database)")
    for col in REQUIRED:
        if col not in table.columns:
            raise InputError(col, "missing", f"a column of the impact table (needed: {', '.join(REQUIRED)})")
    ok = table[table["status"].astype(str) == "ok"]
    if config_id is not None:
        if "config_id" not in ok.columns:
            raise InputError("config_id", "missing", "a column of the impact table when config_id is given")
        ok = ok[ok["config_id"].astype(str) == str(config_id)]
    elif "config_id" in ok.columns:
        configs = sorted(ok["config_id"].dropna().astype(str).unique())
        if len(configs) > 1:
            raise InputError("config_id", configs,
                             "a single configuration per fit: pass config_id=... to choose one")
        config_id = configs[0] if configs else None
    for col in IN_COLUMNS + RE_COLUMNS:
        values = pd.to_numeric(ok[col], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            pos = int(np.flatnonzero(bad)[0])
            first = ok.index[pos]
            raise InputError(col, ok[col].iloc[pos],
                             f"finite numbers in every row with status 'ok' ({int(bad.sum())} bad, first at row {first!r})")
    if ok["point"].isna().any():
        raise InputError("point", "NaN", "a point number in every row with status 'ok'")
    if "sample_id" in ok.columns and ok["sample_id"].nunique(dropna=False) > 1:
        keys = list(zip(ok["sample_id"].astype(str), ok["point"]))
        uniq = sorted(set(keys))
        labels = [f"{s}:{p}" for s, p in uniq]
        lookup = {k: i for i, k in enumerate(uniq)}
        index = np.array([lookup[k] for k in keys], dtype=int)
        sample_ids = [s for s, _ in uniq]
    else:
        uniq = sorted(ok["point"].unique())
        lookup = {k: i for i, k in enumerate(uniq)}
        index = np.array([lookup[k] for k in ok["point"]], dtype=int)
        labels = [_plain(p) for p in uniq]
        sample_ids = ([str(ok["sample_id"].iloc[0])] * len(uniq)
                      if "sample_id" in ok.columns and len(ok) else None)
    if len(labels) < min_points:
        raise InputError("points", len(labels),
                         f">= {min_points} impact points with status 'ok'"
                         + (f" in config_id {config_id!r}" if config_id else ""))
    return Impacts(x=ok[list(IN_COLUMNS)].to_numpy(dtype=float),
                   y=ok[list(RE_COLUMNS)].to_numpy(dtype=float),
                   point_index=index, point_labels=labels, sample_ids=sample_ids,
                   config_id=None if config_id is None else str(config_id),
                   row_ids=ok.index.to_numpy())


def _plain(value):
    """numpy scalar -> Python scalar (for coords and JSON)."""
    return value.item() if hasattr(value, "item") else value


def sufficient_statistics(imp: Impacts) -> dict[str, np.ndarray]:
    """Per-point ``n`` (P,), ``S_xx``, ``S_yx``, ``S_yy`` (P, 3, 3)."""
    P = imp.n_points
    S_xx = np.zeros((P, 3, 3))
    S_yx = np.zeros((P, 3, 3))
    S_yy = np.zeros((P, 3, 3))
    np.add.at(S_xx, imp.point_index, imp.x[:, :, None] * imp.x[:, None, :])
    np.add.at(S_yx, imp.point_index, imp.y[:, :, None] * imp.x[:, None, :])
    np.add.at(S_yy, imp.point_index, imp.y[:, :, None] * imp.y[:, None, :])
    return {"n": imp.counts, "S_xx": S_xx, "S_yx": S_yx, "S_yy": S_yy}


@dataclass
class Priors:
    """Prior settings of the hierarchical model (see docs/bouncing.md).

    ``sigma_prior_sd=None`` means: the largest standard deviation of the
    reflected components in the data (a weakly informative, unit-aware scale).
    """

    M_a_prior_mean: tuple = (0.0,) * 9
    M_a_prior_sd: float = 2.0
    tau_a_prior_sd: float = 1.0
    sigma_prior_sd: float | None = None
    lkj_eta_a: float = 2.0
    lkj_eta: float = 2.0

    def to_data(self, imp: Impacts) -> dict:
        mean = np.asarray(check_each("M_a_prior_mean", self.M_a_prior_mean, -np.inf, np.inf, low_open=True,
                                     high_open=True, length=9, note="row-major vec(A)"), dtype=float)
        sigma_sd = self.sigma_prior_sd
        if sigma_sd is None:
            sigma_sd = float(max(np.std(imp.y, axis=0).max(), 1e-6))
        for name, value in (("M_a_prior_sd", self.M_a_prior_sd), ("tau_a_prior_sd", self.tau_a_prior_sd),
                            ("sigma_prior_sd", sigma_sd), ("lkj_eta_a", self.lkj_eta_a),
                            ("lkj_eta", self.lkj_eta)):
            check_range(name, value, 0.0, np.inf, low_open=True, high_open=True)
        return {"M_a_prior_mean": mean, "M_a_prior_sd": float(self.M_a_prior_sd),
                "tau_a_prior_sd": float(self.tau_a_prior_sd), "sigma_prior_sd": float(sigma_sd),
                "lkj_eta_a": float(self.lkj_eta_a), "lkj_eta": float(self.lkj_eta)}


def suffstat_data(imp: Impacts, priors: Priors | None = None) -> dict:
    """Data of ``hierarchical_suffstat.stan`` and ``hierarchical_suffstat_nc.stan``."""
    ss = sufficient_statistics(imp)
    return {"P": imp.n_points, "n": ss["n"].astype(int), "S_xx": ss["S_xx"], "S_yx": ss["S_yx"],
            "S_yy": ss["S_yy"], **(priors or Priors()).to_data(imp)}


def design_groups(imp: Impacts) -> tuple[np.ndarray, np.ndarray]:
    """Group the points by their set of incident velocities (their *design*).

    Two points whose impacts have the same multiset of V_in rows (bitwise)
    have the same S_xx, hence, in the marginal model, the same covariance
    Sigma_a + Sigma kron S_xx^-1 of their least-squares operators: the
    program factorises it once per group. A campaign gives every point the
    same grid of incident conditions (paper Table 2), so its points form one
    group; a table with random incident conditions has one group per point.

    Returns
    -------
    design : ndarray (P,)
        1-based group of each point.
    S_xx : ndarray (P, 3, 3)
        sum_k x x' of each point, computed from the group's rows in one
        canonical (sorted) order, so that the members of a group have
        bitwise-identical matrices.
    """
    keys: dict[bytes, int] = {}
    design = np.empty(imp.n_points, dtype=int)
    S_xx = np.empty((imp.n_points, 3, 3))
    canonical: list[np.ndarray] = []
    for p in range(imp.n_points):
        x = imp.x[imp.point_index == p]
        x = np.ascontiguousarray(x[np.lexsort(x.T[::-1])], dtype="<f8")   # rows sorted: order-free key
        key = x.tobytes()
        if key not in keys:
            keys[key] = len(keys)
            canonical.append(x.T @ x)
        design[p] = keys[key] + 1
        S_xx[p] = canonical[keys[key]]
    return design, S_xx


def marginal_data(imp: Impacts, priors: Priors | None = None, *, generate_A: bool = False) -> dict:
    """Data of ``hierarchical_marginal.stan``: :func:`suffstat_data` plus the design groups.

    ``generate_A``: draw A_p and the per-point log-likelihood in the Stan
    program's generated quantities (slow to decode with PyStan) instead of
    in numpy after sampling (:mod:`rockpipe.bouncing.marginal`).
    """
    out = suffstat_data(imp, priors)
    design, S_xx = design_groups(imp)
    out.update({"K": int(design.max()), "design": design, "S_xx": S_xx, "generate_A": int(bool(generate_A))})
    return out


def impacts_data(imp: Impacts, priors: Priors | None = None) -> dict:
    """Data of ``hierarchical_impacts.stan``."""
    return {"P": imp.n_points, "N": len(imp.x), "point": imp.point_index + 1, "x": imp.x, "y": imp.y,
            "compute_log_lik": 1, **(priors or Priors()).to_data(imp)}


def classical_data(imp: Impacts, *, R_prior_sd: float = 2.0, tau_prior_sd: float = 1.0,
                   s_prior_sd: float | None = None) -> dict:
    """Data of ``classical.stan`` (rotation unused)."""
    if s_prior_sd is None:
        s_prior_sd = float(max(np.std(imp.y[:, :2], axis=0).max(), 1e-6))
    return {"P": imp.n_points, "N": len(imp.x), "point": imp.point_index + 1,
            "vx_in": imp.x[:, 0], "vy_in": imp.x[:, 1], "vx_re": imp.y[:, 0], "vy_re": imp.y[:, 1],
            "R_prior_sd": float(R_prior_sd), "tau_prior_sd": float(tau_prior_sd),
            "s_prior_sd": float(s_prior_sd)}


def build_stan_data(table: pd.DataFrame, model: str = "hierarchical", *, config_id: str | None = None,
                    priors: Priors | None = None) -> dict:
    """Stan data for ``model`` ("hierarchical" sufficient statistics,
    "hierarchical_impacts" or "classical") straight from a table."""
    imp = select_impacts(table, config_id=config_id)
    if model == "hierarchical":
        return suffstat_data(imp, priors)
    if model == "hierarchical_impacts":
        return impacts_data(imp, priors)
    if model == "classical":
        return classical_data(imp)
    raise InputError("model", model, "'hierarchical', 'hierarchical_impacts' or 'classical'")
