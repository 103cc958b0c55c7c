"""A library of posterior fits, one per configuration of a campaign.

Layout of a library folder::

    index.json           one entry per configuration (see below)
    <config>.nc          the InferenceData of the fit (config_id with "/" -> "__")

Each entry of ``index.json`` (``{"version": 1, "entries": {config_id: entry}}``)
holds ``config_id``, ``sample_id``, ``grain_shape``, ``rb_rm`` (R_b/R_m),
``porosity``, ``file`` (relative to the folder), ``database_sha256`` (the
:meth:`rockpipe.bouncing.data.Impacts.digest` of the fitted impacts, the same
value as the fit's ``database_sha256`` attribute), ``model``,
``parametrization``, the NUTS settings, ``n_points``, ``n_impacts`` and a
diagnostics summary (``diagnostics_ok``, ``rhat``, ``ess_bulk``, ``ess_tail``,
``divergences``, ``failures``).

:func:`fit_library` is resumable: a configuration whose entry has the same
database hash, model and sampler settings, and whose file exists, is not
fitted again.

Lookup rule between fitted R_b/R_m (the rule of
:class:`rockpipe.trajectory.bounce.MatrixBounceLaw`)
-----------------------------------------------------------------------
For a grain shape (and porosity, see below) the fitted R_b/R_m values are
the nodes. For ``r_k <= r <= r_k+1``, with ``w = (r - r_k)/(r_k+1 - r_k)``,
draw ``j`` of the result (``j = 0..n-1``, ``n = max(n_k, n_k+1)``) pairs
draw ``floor(u_j n_k)`` of node k with draw ``floor(u_j n_k+1)`` of node
k+1, ``u_j = (j + 1/2)/n``, and takes

    M_a   = (1 - w) M_k + w M_k+1
    L     = (1 - w) L_k + w L_k+1,     L = chol(Sigma_a)
    Sigma_a = L L'

so the node distributions are reproduced exactly at the nodes and the
covariance stays positive semi-definite in between. Outside the fitted
range ``r`` is clamped to the nearest node with a :class:`UserWarning`.

Porosity is not interpolated: ``porosity=None`` needs a single fitted
porosity per shape (else :class:`~rockpipe.errors.InputError` lists them);
a given porosity selects the nearest fitted one (warning when it differs by
more than ``porosity_tol``).
"""

from __future__ import annotations

import json
import re
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..checks import check_range
from ..errors import InputError, RockpipeError
from ..rundir import write_json_atomic
from . import data as _data
from .fit import ADAPT_DELTA, DEFAULT_ADAPT_DELTA, ConvergenceError, fit_bouncing_model, load
from .simulate import COEFFICIENTS

INDEX_FILE = "index.json"
INDEX_VERSION = 1
#: Attributes of a fit compared to decide whether an entry is up to date.
SETTINGS_KEYS = ("model", "chains", "warmup", "draws", "seed", "adapt_delta")
_CONFIG_RE = re.compile(r"^(?P<sample>.+)/Rb(?P<ratio>[0-9.eE+-]+)$")


class LibraryError(RockpipeError):
    """A library folder is missing, unreadable, or some configurations failed."""


def parse_config_id(config_id: str) -> tuple[str, float | None]:
    """``"<sample_id>/Rb<ratio>"`` (rockpipe.campaign.run.config_id) -> (sample_id, ratio)."""
    m = _CONFIG_RE.match(str(config_id))
    if not m:
        return str(config_id), None
    try:
        return m.group("sample"), float(m.group("ratio"))
    except ValueError:
        return str(config_id), None


def config_file_name(config_id: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.+-]", "_", str(config_id).replace("/", "__"))
    return f"{safe}.nc"


def campaign_configs(campaign_dir: str | Path, table=None) -> list[dict]:
    """The configurations of a campaign: config_id, sample_id, grain_shape, rb_rm, porosity.

    Shape and porosity come from ``campaign.json`` (``samples``); R_b/R_m is
    parsed from the config id. Missing metadata gives ``grain_shape="unknown"``
    and ``porosity=None``.
    """
    from ..campaign.database import load_database, read_metadata

    if table is None:
        table = load_database(campaign_dir)
    try:
        samples = read_metadata(campaign_dir).get("samples", {}) or {}
    except (OSError, ValueError):
        samples = {}
    out = []
    for cid in sorted(table["config_id"].dropna().astype(str).unique()):
        sample_id, ratio = parse_config_id(cid)
        rows = table[table["config_id"].astype(str) == cid]
        if "sample_id" in rows and rows["sample_id"].nunique() == 1:
            sample_id = str(rows["sample_id"].iloc[0])
        meta = samples.get(sample_id, {})
        por = meta.get("porosity")
        out.append({"config_id": cid, "sample_id": sample_id,
                    "grain_shape": str(meta.get("grain_shape") or "unknown"),
                    "rb_rm": ratio, "porosity": None if por is None else float(por)})
    return out


def _summary(idata) -> dict:
    report = json.loads(idata.attrs.get("diagnostics", "{}") or "{}")
    return {"diagnostics_ok": bool(int(idata.attrs.get("diagnostics_ok", 0))),
            **{k: report.get(k) for k in ("rhat", "ess_bulk", "ess_tail", "divergences", "treedepth_saturation",
                                          "bfmi")},
            "failures": report.get("failures", [])}


def fit_library(campaign_dir: str | Path, out_dir: str | Path, *, model: str = "hierarchical",
                parametrization: str = "auto", chains: int = 4, warmup: int = 500, draws: int = 500,
                seed: int = 1, backend: str = "auto", config_ids=None, force: bool = False,
                progress=None, **fit_kwargs) -> "PosteriorLibrary":
    """Fit every configuration of a campaign database into a library folder.

    Parameters
    ----------
    campaign_dir : path
        Campaign folder (``parts/*.parquet``, ``campaign.json``).
    out_dir : path
        Library folder (created; an existing one is resumed).
    model, parametrization, chains, warmup, draws, seed, backend, **fit_kwargs
        Passed to :func:`rockpipe.bouncing.fit.fit_bouncing_model`
        (``on_failure`` is forced to ``"ignore"``: the outcome is recorded in
        the index as ``diagnostics_ok``).
    config_ids : list of str, optional
        Only these configurations.
    force : bool
        Refit even up-to-date entries.
    progress : callable, optional
        Called with one message string per configuration.

    Returns
    -------
    PosteriorLibrary
        With ``.fitted``, ``.skipped`` and ``.errors`` (config_id -> message:
        bad input such as too few points) of this run.
    """
    campaign_dir, out_dir = Path(campaign_dir), Path(out_dir)
    if not campaign_dir.is_dir():
        raise LibraryError(f"campaign folder {campaign_dir} does not exist")
    table = load_campaign_table(campaign_dir)
    if not len(table):
        raise LibraryError(f"campaign folder {campaign_dir} has no impacts (no parts/part-*.parquet)")
    configs = campaign_configs(campaign_dir, table)
    if config_ids is not None:
        wanted = [str(c) for c in config_ids]
        known = {c["config_id"] for c in configs}
        missing = [c for c in wanted if c not in known]
        if missing:
            raise InputError("config_id", missing[0], f"one of {sorted(known)}")
        configs = [c for c in configs if c["config_id"] in wanted]
    out_dir.mkdir(parents=True, exist_ok=True)
    index = _read_index(out_dir) if (out_dir / INDEX_FILE).exists() else {}
    # The resolved NUTS target acceptance is part of the settings: a library fitted at another
    # adapt_delta (e.g. before the marginal model's default became 0.99) is refitted, not reused.
    adapt_delta = fit_kwargs.get("adapt_delta")
    if adapt_delta is None:
        adapt_delta = DEFAULT_ADAPT_DELTA.get(model, ADAPT_DELTA)
    settings = {"model": model, "chains": int(chains), "warmup": int(warmup), "draws": int(draws),
                "seed": int(seed), "adapt_delta": float(adapt_delta)}
    fitted, skipped, errors = [], [], {}
    say = progress or (lambda msg: None)
    for cfg in configs:
        cid = cfg["config_id"]
        try:
            digest = _data.select_impacts(table, config_id=cid).digest()
        except InputError as exc:
            errors[cid] = str(exc)
            say(f"{cid}: not fitted ({exc})")
            continue
        old = index.get(cid)
        if (not force and old is not None and old.get("database_sha256") == digest
                and all(old.get(k) == v for k, v in settings.items())
                and (out_dir / old["file"]).is_file()):
            skipped.append(cid)
            say(f"{cid}: up to date, skipped")
            continue
        t0 = time.perf_counter()
        path = out_dir / config_file_name(cid)
        kwargs = {**fit_kwargs, "on_failure": "ignore"}
        try:
            idata = fit_bouncing_model(table, model=model, parametrization=parametrization, chains=chains,
                                       warmup=warmup, draws=draws, seed=seed, backend=backend,
                                       config_id=cid, output=path, **kwargs)
        except InputError as exc:
            errors[cid] = str(exc)
            say(f"{cid}: not fitted ({exc})")
            continue
        entry = {**cfg, "file": path.name, "database_sha256": idata.attrs["database_sha256"], **settings,
                 "parametrization": idata.attrs.get("parametrization"),
                 "n_points": int(idata.attrs["n_points"]), "n_impacts": int(idata.attrs["n_impacts"]),
                 "backend": idata.attrs.get("backend"), "fit_seconds": round(time.perf_counter() - t0, 2),
                 **_summary(idata)}
        index[cid] = entry
        _write_index(out_dir, index)          # after every config: an interrupted run resumes
        fitted.append(cid)
        say(f"{cid}: fitted in {entry['fit_seconds']:.1f} s, diagnostics "
            f"{'ok' if entry['diagnostics_ok'] else 'FAILED'}")
    _write_index(out_dir, index)
    lib = PosteriorLibrary(out_dir, index)
    lib.fitted, lib.skipped, lib.errors = fitted, skipped, errors
    return lib


def load_campaign_table(folder: str | Path):
    """load_database, with a missing column reported as an InputError naming it."""
    import pandas as pd

    from ..campaign.database import COLUMNS, load_database, parts_folder
    try:
        return load_database(Path(folder))
    except KeyError:
        for part in sorted(parts_folder(Path(folder)).glob("part-*.parquet")):
            missing = [c for c in COLUMNS if c not in pd.read_parquet(part).columns]
            if missing:
                raise InputError(missing[0], "missing", f"a column of every database part ({part.name} lacks "
                                 f"{', '.join(missing)})") from None
        raise


def _read_index(folder: Path) -> dict:
    try:
        payload = json.loads((folder / INDEX_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise LibraryError(f"cannot read {folder / INDEX_FILE}: {exc}") from exc
    if not isinstance(payload, dict) or "entries" not in payload:
        raise LibraryError(f"{folder / INDEX_FILE} is not a posterior-library index (no 'entries')")
    return dict(payload["entries"])


def _write_index(folder: Path, index: dict) -> None:
    write_json_atomic(folder / INDEX_FILE, {"version": INDEX_VERSION, "entries": index},
                      default=lambda v: v.item() if hasattr(v, "item") else str(v))


def node_draws(idata) -> tuple[np.ndarray, np.ndarray]:
    """Posterior draws of ``M_a`` [n, 9] and ``Sigma_a`` [n, 9, 9], read by name.

    Variables and coefficient order are selected by their names in the
    ``posterior`` group (``coefficient``/``coefficient2`` = a_xx ... a_ww,
    row-major), never by position; draws are flattened chain-major.
    """
    post = idata.posterior
    for name in ("M_a", "Sigma_a"):
        if name not in post:
            raise InputError("posterior", f"no variable {name}", "a fit of the hierarchical model")
    coef = list(COEFFICIENTS)
    M = post["M_a"].sel(coefficient=coef).transpose("chain", "draw", "coefficient").values
    S = post["Sigma_a"].sel(coefficient=coef, coefficient2=coef).transpose(
        "chain", "draw", "coefficient", "coefficient2").values
    return M.reshape(-1, 9), S.reshape(-1, 9, 9)


def _cholesky(S: np.ndarray) -> np.ndarray:
    return np.linalg.cholesky(0.5 * (S + np.swapaxes(S, -1, -2)) + 1e-14 * np.eye(S.shape[-1]))


@dataclass
class Lookup:
    """Result of :meth:`PosteriorLibrary.lookup`.

    ``M_a`` [n, 9], ``Sigma_a`` [n, 9, 9] and ``L`` (Cholesky factors) per
    draw; ``nodes`` the (config_id, weight) pairs used; ``clamped`` whether
    R_b/R_m was outside the fitted range.
    """

    M_a: np.ndarray
    Sigma_a: np.ndarray
    L: np.ndarray
    grain_shape: str
    rb_rm: float
    porosity: float | None
    nodes: list = field(default_factory=list)
    clamped: bool = False


class PosteriorLibrary:
    """A library folder (see the module docstring)."""

    def __init__(self, folder: str | Path, index: dict):
        self.folder = Path(folder)
        self.index = dict(index)
        self.fitted: list = []
        self.skipped: list = []
        self.errors: dict = {}
        self._cache: dict = {}

    @classmethod
    def load(cls, folder: str | Path) -> "PosteriorLibrary":
        folder = Path(folder)
        if not (folder / INDEX_FILE).is_file():
            raise LibraryError(f"{folder} is not a posterior library (no {INDEX_FILE})")
        return cls(folder, _read_index(folder))

    # ------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self.index)

    @property
    def config_ids(self) -> list[str]:
        return sorted(self.index)

    def table(self):
        """The index as a DataFrame (one row per configuration)."""
        import pandas as pd
        rows = [{k: v for k, v in e.items() if k not in ("failures", "bfmi")} for e in self.index.values()]
        df = pd.DataFrame(rows)
        return df.sort_values(["grain_shape", "rb_rm", "config_id"]).reset_index(drop=True) if len(df) else df

    def idata(self, config_id: str):
        """The InferenceData of a configuration (read once, then cached)."""
        if config_id not in self.index:
            raise InputError("config_id", config_id, f"one of {self.config_ids}")
        if config_id not in self._cache:
            path = self.folder / self.index[config_id]["file"]
            if not path.is_file():
                raise LibraryError(f"library file {path} of {config_id} is missing")
            self._cache[config_id] = load(path)
        return self._cache[config_id]

    def draws(self, config_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(M_a [n, 9], Sigma_a [n, 9, 9]) of a configuration, read by name."""
        return node_draws(self.idata(config_id))

    # ------------------------------------------------------------ selection
    def _entries(self, grain_shape: str, porosity: float | None, porosity_tol: float) -> list[dict]:
        shape = str(grain_shape)
        entries = [e for e in self.index.values() if str(e["grain_shape"]) == shape and e.get("rb_rm") is not None]
        if not entries:
            shapes = sorted({str(e["grain_shape"]) for e in self.index.values()})
            raise InputError("grain_shape", grain_shape, f"one of the fitted shapes {shapes}")
        pors = sorted({e.get("porosity") for e in entries}, key=lambda p: (p is None, p or 0.0))
        if porosity is None:
            if len(pors) > 1:
                raise InputError("porosity", None, f"one of the fitted porosities of {shape!r}: {pors}")
            chosen = pors[0]
        else:
            known = [p for p in pors if p is not None]
            if not known:
                raise InputError("porosity", porosity, f"None: the {shape!r} entries have no porosity")
            chosen = min(known, key=lambda p: abs(p - float(porosity)))
            if abs(chosen - float(porosity)) > porosity_tol:
                warnings.warn(f"porosity {porosity:g} not fitted for {shape!r}; using the nearest, {chosen:g}",
                              UserWarning, stacklevel=3)
        entries = [e for e in entries if e.get("porosity") == chosen]
        entries.sort(key=lambda e: float(e["rb_rm"]))
        ratios = [float(e["rb_rm"]) for e in entries]
        if len(set(ratios)) != len(ratios):
            dup = sorted({r for r in ratios if ratios.count(r) > 1})
            raise InputError("library", f"several configs at R_b/R_m {dup} for {shape!r}",
                             "one configuration per (grain shape, R_b/R_m, porosity)")
        for e in entries:
            if not e.get("diagnostics_ok", True):
                warnings.warn(f"library entry {e['config_id']} failed its sampler diagnostics: "
                              f"{'; '.join(e.get('failures', []))}", UserWarning, stacklevel=3)
        return entries

    def lookup(self, grain_shape: str, rb_rm: float, porosity: float | None = None, *,
               porosity_tol: float = 1e-3) -> Lookup:
        """Posterior draws of (M_a, Sigma_a) at ``(grain_shape, rb_rm, porosity)``.

        Interpolates between the two bracketing fitted R_b/R_m (module
        docstring); clamps with a warning outside the fitted range.
        """
        r = float(check_range("rb_rm", rb_rm, 0.0, np.inf, low_open=True, high_open=True, note="R_b/R_m"))
        entries = self._entries(grain_shape, porosity, porosity_tol)
        nodes = np.array([float(e["rb_rm"]) for e in entries])
        por = entries[0].get("porosity")
        clamped = bool(r < nodes[0] or r > nodes[-1])
        if clamped:
            warnings.warn(f"R_b/R_m = {r:g} outside the fitted range [{nodes[0]:g}, {nodes[-1]:g}] of "
                          f"{grain_shape!r}; clamped", UserWarning, stacklevel=2)
        rc = float(np.clip(r, nodes[0], nodes[-1]))
        k = int(np.clip(np.searchsorted(nodes, rc, side="right") - 1, 0, max(len(nodes) - 2, 0)))
        if len(nodes) == 1 or rc == nodes[k]:
            M, S = self.draws(entries[k]["config_id"])
            return Lookup(M, S, _cholesky(S), str(grain_shape), r, por, [(entries[k]["config_id"], 1.0)], clamped)
        w = (rc - nodes[k]) / (nodes[k + 1] - nodes[k])
        M0, S0 = self.draws(entries[k]["config_id"])
        M1, S1 = self.draws(entries[k + 1]["config_id"])
        n = max(len(M0), len(M1))
        u = (np.arange(n) + 0.5) / n
        i0 = np.minimum((u * len(M0)).astype(int), len(M0) - 1)
        i1 = np.minimum((u * len(M1)).astype(int), len(M1) - 1)
        M = (1 - w) * M0[i0] + w * M1[i1]
        L = (1 - w) * _cholesky(S0[i0]) + w * _cholesky(S1[i1])
        S = L @ np.swapaxes(L, -1, -2)
        return Lookup(M, S, L, str(grain_shape), r, por,
                      [(entries[k]["config_id"], 1 - w), (entries[k + 1]["config_id"], w)], clamped)

    def to_bounce_law(self, porosity: float | dict | None = None, *, grain_shapes=None,
                      include_failed: bool = True, porosity_tol: float = 1e-3):
        """A :class:`rockpipe.trajectory.bounce.MatrixBounceLaw` from the posterior draws.

        One node per fitted ``(grain_shape, R_b/R_m)``, with every posterior
        draw of ``M_a`` and ``Sigma_a`` (read by name). ``porosity`` (a
        number, or ``{shape: porosity}``) picks the porosity per shape as in
        :meth:`lookup`. ``include_failed=False`` drops entries that failed
        their diagnostics.
        """
        from ..trajectory.bounce import MatrixBounceLaw

        shapes = sorted({str(e["grain_shape"]) for e in self.index.values()}) if grain_shapes is None \
            else [str(s) for s in grain_shapes]
        nodes = {}
        for shape in shapes:
            por = porosity.get(shape) if isinstance(porosity, dict) else porosity
            for e in self._entries(shape, por, porosity_tol):
                if not include_failed and not e.get("diagnostics_ok", True):
                    continue
                nodes[(shape, float(e["rb_rm"]))] = self.draws(e["config_id"])
        if not nodes:
            raise LibraryError(f"no usable entries in {self.folder} for shapes {shapes}")
        return MatrixBounceLaw(nodes)


__all__ = ["ConvergenceError", "INDEX_FILE", "LibraryError", "Lookup", "PosteriorLibrary", "campaign_configs",
           "config_file_name", "fit_library", "load_campaign_table", "node_draws", "parse_config_id"]
