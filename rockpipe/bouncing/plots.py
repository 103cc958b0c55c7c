"""Figures 7-9 of the reference paper from a posterior library (PNG, Agg backend).

* :func:`figure7` -- distribution of each of the 9 coefficients a_i for
  two (or more) configurations, e.g. discs vs clumps: the posterior
  predictive density of a_i for a new impact point, i.e. the mixture over
  posterior draws of N(m_i, s_i) with m_i = M_a[i], s_i = sqrt(Sigma_a[i, i]),
  drawn as curves, one panel per coefficient; each curve is evaluated on a
  grid spanning its own range (:func:`density_grid`), so narrow and wide
  coefficients are equally smooth.
* :func:`figure8` / :func:`figure9` -- m_i and s_i against R_b/R_m across
  the library (posterior median and central interval), one panel per
  coefficient, one line per (grain shape, porosity).
* :func:`library_plots` -- all three into a folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .simulate import COEFFICIENTS

LABELS = {c: f"$a_{{{c[2:]}}}$" for c in COEFFICIENTS}


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    return plt


def _grid(plt, title):
    fig, axes = plt.subplots(3, 3, figsize=(11, 9), constrained_layout=True)
    fig.suptitle(title)
    return fig, axes.ravel()


def predictive_density(M: np.ndarray, S: np.ndarray, grid: np.ndarray, i: int) -> np.ndarray:
    """Density of a_i on ``grid``: mean over draws of N(M[:, i], sqrt(S[:, i, i]))."""
    m = M[:, i][:, None]
    s = np.sqrt(np.maximum(S[:, i, i], 1e-300))[:, None]
    return (np.exp(-0.5 * ((grid[None] - m) / s) ** 2) / (s * np.sqrt(2 * np.pi))).mean(0)


def density_grid(M: np.ndarray, S: np.ndarray, i: int, n: int = 400, width: float = 5.0) -> np.ndarray:
    """Grid for the density of a_i adapted to this mixture's own range.

    Spans [min_s(M_i - width s_i), max_s(M_i + width s_i)] over the draws s,
    so a narrow coefficient gets all ``n`` points across its own peak (one
    grid shared by configurations of very different widths leaves the
    narrow curve with a handful of points: jagged).
    """
    s = np.sqrt(np.maximum(S[:, i, i], 0.0))
    lo, hi = float((M[:, i] - width * s).min()), float((M[:, i] + width * s).max())
    if not hi > lo:                                  # degenerate (s = 0 and one value)
        lo, hi = lo - 1e-6, hi + 1e-6
    return np.linspace(lo, hi, n)


def figure7(library, config_ids, out: str | Path, *, labels=None, max_draws: int = 400) -> Path:
    """Figure 7: predictive distribution of each a_i for the given configurations."""
    plt = _plt()
    config_ids = list(config_ids)
    labels = list(labels) if labels is not None else [
        f"{library.index[c]['grain_shape']}, R_b/R_m={library.index[c]['rb_rm']:g}" for c in config_ids]
    draws = []
    for cid in config_ids:
        M, S = library.draws(cid)
        step = max(1, len(M) // max_draws)
        draws.append((M[::step], S[::step]))
    fig, axes = _grid(plt, "Distribution of the coefficients of A (posterior predictive, new impact point)")
    for i, (ax, name) in enumerate(zip(axes, COEFFICIENTS)):
        for (M, S), lab in zip(draws, labels):
            grid = density_grid(M, S, i)                  # each curve on its own range
            ax.plot(grid, predictive_density(M, S, grid, i), label=lab)
        ax.set_xlabel(LABELS[name])
        ax.set_ylabel("density")
    axes[0].legend(fontsize=8)
    return _save(fig, plt, out)


def _series(library, stat: str, prob: float):
    """{(shape, porosity): (rb [k], median [k, 9], lo [k, 9], hi [k, 9])}."""
    groups: dict = {}
    for cid, e in library.index.items():
        if e.get("rb_rm") is None:
            continue
        groups.setdefault((str(e["grain_shape"]), e.get("porosity")), []).append((float(e["rb_rm"]), cid))
    q = [(1 - prob) / 2, 0.5, 1 - (1 - prob) / 2]
    out = {}
    for key, items in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0.0)):
        items.sort()
        rows = []
        for _, cid in items:
            M, S = library.draws(cid)
            values = M if stat == "m" else np.sqrt(np.diagonal(S, axis1=1, axis2=2))
            rows.append(np.quantile(values, q, axis=0))          # (3, 9)
        rows = np.array(rows)                                    # (k, 3, 9)
        out[key] = (np.array([r for r, _ in items]), rows[:, 1], rows[:, 0], rows[:, 2])
    return out


def _figure_vs_rb(library, stat: str, out, prob: float) -> Path:
    plt = _plt()
    name = "m_i (mean of a_i)" if stat == "m" else "s_i (standard deviation of a_i)"
    fig, axes = _grid(plt, f"{name} against R_b/R_m (posterior median, {prob:.0%} interval)")
    for (shape, por), (rb, med, lo, hi) in _series(library, stat, prob).items():
        lab = shape if por is None else f"{shape}, porosity {por:.3f}"
        for i, ax in enumerate(axes):
            line, = ax.plot(rb, med[:, i], marker="o", label=lab)
            ax.errorbar(rb, med[:, i], yerr=[med[:, i] - lo[:, i], hi[:, i] - med[:, i]], fmt="none",
                        ecolor=line.get_color(), capsize=3)
    for i, ax in enumerate(axes):
        ax.set_xlabel("$R_b/R_m$")
        ax.set_ylabel(("$m$" if stat == "m" else "$s$") + f" of {LABELS[COEFFICIENTS[i]]}")
    axes[0].legend(fontsize=8)
    return _save(fig, plt, out)


def figure8(library, out: str | Path, prob: float = 0.9) -> Path:
    """Figure 8: m_i against R_b/R_m."""
    return _figure_vs_rb(library, "m", out, prob)


def figure9(library, out: str | Path, prob: float = 0.9) -> Path:
    """Figure 9: s_i against R_b/R_m."""
    return _figure_vs_rb(library, "s", out, prob)


def default_pair(library) -> list[str]:
    """Two configurations for Figure 7: different shapes at the closest R_b/R_m if possible."""
    entries = sorted(library.index.values(), key=lambda e: (float(e.get("rb_rm") or 0), e["config_id"]))
    shapes = sorted({str(e["grain_shape"]) for e in entries})
    if len(shapes) >= 2:
        best = None
        for a in entries:
            for b in entries:
                if str(a["grain_shape"]) == shapes[0] and str(b["grain_shape"]) == shapes[1]:
                    d = abs(float(a.get("rb_rm") or 0) - float(b.get("rb_rm") or 0))
                    if best is None or d < best[0]:
                        best = (d, [a["config_id"], b["config_id"]])
        return best[1]
    return [e["config_id"] for e in (entries[:1] + entries[-1:])] if len(entries) > 1 else \
        [entries[0]["config_id"]]


def library_plots(library, out_dir: str | Path, config_ids=None) -> dict[str, Path]:
    """Write figure7.png, figure8.png and figure9.png into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return {"figure7": figure7(library, config_ids or default_pair(library), out_dir / "figure7.png"),
            "figure8": figure8(library, out_dir / "figure8.png"),
            "figure9": figure9(library, out_dir / "figure9.png")}


def _save(fig, plt, out) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
