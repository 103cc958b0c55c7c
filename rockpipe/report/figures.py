"""Figures of the main job's report (PNG, Agg backend): the bed, the EL1 histograms, the hazard maps.

Each function takes plain arrays (no rockpipe objects), writes one PNG and
returns its path, so it can be tested on small synthetic inputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    return plt


def _save(fig, plt, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, metadata={"Software": None})   # no version stamp: same inputs, same bytes
    plt.close(fig)
    return path


def bed_figure(x, y, radius, path, *, impact_points=(), title: str = "") -> Path:
    """The soil sample: one circle per disc (x, y, radius [m]) and the impact points [m] on top.

    Parameters
    ----------
    x, y, radius : array_like
        Disc centres and radii [m].
    path : path
        PNG to write.
    impact_points : array_like
        Abscissae of the impact points [m], drawn as ticks above the bed.
    """
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    x, y, r = (np.asarray(a, float) for a in (x, y, radius))
    if not (x.shape == y.shape == r.shape) or x.ndim != 1 or not len(x):
        raise InputError("bed", f"x {x.shape}, y {y.shape}, radius {r.shape}", "three 1-D arrays of equal length > 0")
    plt = _plt()
    width = float((x + r).max() - (x - r).min())
    height = float((y + r).max() - min((y - r).min(), 0.0))
    fig, ax = plt.subplots(figsize=(10, max(1.8, 10 * height / max(width, 1e-9) + 0.8)))
    ax.add_collection(PatchCollection([Circle((a, b), c) for a, b, c in zip(x, y, r)], facecolor="0.75",
                                      edgecolor="0.3", linewidth=0.3))
    top = float((y + r).max())
    for p in np.asarray(impact_points, float):
        ax.plot([p, p], [top + 0.05 * height, top + 0.15 * height], color="tab:red", lw=1)
    ax.set_xlim((x - r).min(), (x + r).max())
    ax.set_ylim(min((y - r).min(), 0.0), top + 0.2 * height)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{len(x)} discs; red ticks: impact points", fontsize=9)
    fig.tight_layout()
    return _save(fig, plt, path)


def el1_figure(h_max, ec_max, path, *, reference: dict | None = None, line: str = "EL1", bins: int = 30) -> Path:
    """Histograms of H^max [m] and Ec^max [J] at an evaluation line, with reference mean +- sd bands.

    Parameters
    ----------
    h_max, ec_max : array_like
        Per-boulder maximum passing height [m] and translational kinetic energy [J] of the crossings.
    path : path
        PNG to write.
    reference : dict, optional
        ``{label: {"H_mean": m, "H_sd": m, "Ec_mean": kJ, "Ec_sd": kJ}}`` drawn as a marker with an
        error bar above each histogram (e.g. the paper's experiments and simulations).
    """
    h = np.asarray(h_max, float)
    e = np.asarray(ec_max, float) / 1e3
    h, e = h[np.isfinite(h)], e[np.isfinite(e)]
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    colors = ("tab:red", "tab:green", "tab:purple")
    for ax, a, label, mk, sk in ((axes[0], h, "H^max [m]", "H_mean", "H_sd"),
                                 (axes[1], e, "Ec^max [kJ]", "Ec_mean", "Ec_sd")):
        # the axis ends at the 99th percentile (or past the references): a few extreme maxima would
        # otherwise squeeze the bulk of the distribution into one bar
        top = max([float(np.percentile(a, 99)) if a.size else 1.0]
                  + [ref[mk] + 2 * ref[sk] for ref in (reference or {}).values()])
        if a.size:
            n_out = int((a > top).sum())
            ax.hist(np.minimum(a, top), bins=bins, range=(0, top), density=True, color="0.6",
                    label=f"this run ({a.size} crossings): {a.mean():.3g} +- {a.std(ddof=1) if a.size > 1 else 0:.3g}"
                          + (f"\n{n_out} above {top:.3g}, counted in the last bar" if n_out else ""))
        ymax = ax.get_ylim()[1] if a.size else 1.0
        for k, (name, ref) in enumerate((reference or {}).items()):
            yk = ymax * (0.9 - 0.1 * k)
            ax.errorbar([ref[mk]], [yk], xerr=[[ref[sk]], [ref[sk]]], fmt="o", color=colors[k % 3], capsize=4,
                        label=f"{name}: {ref[mk]:g} +- {ref[sk]:g}")
        ax.set_xlabel(label)
        ax.set_ylabel("density")
        ax.set_xlim(left=0)
        ax.legend(fontsize=7)
    fig.suptitle(f"{line}: distributions of the simulated maxima (bars: mean +- sd)", fontsize=10)
    fig.tight_layout()
    return _save(fig, plt, path)


def hazard_maps(x0: float, y0: float, dx: float, dy: float, layers, path, *, contour=(), lines=(),
                release=None, level: float = 0.01) -> Path:
    """Stacked maps of cell rasters (rows south to north) with the pass-frequency contour and the lines.

    Parameters
    ----------
    x0, y0, dx, dy : float
        Lower-left corner and cell size of the grid [m].
    layers : list of (title, 2-D array, colour-bar label, log)
        Rasters to draw (NaN = never passed), ``log`` for a logarithmic colour scale.
    path : path
        PNG to write.
    contour : list of (m, 2) arrays
        Polylines of the ``level`` pass-frequency contour [m] (red).
    lines : list of (name, (m, 2) array)
        Evaluation lines [m] (blue).
    release : (k, 2) array, optional
        Release points [m] (green).
    """
    from matplotlib.colors import LogNorm

    layers = list(layers)
    if not layers:
        raise InputError("layers", layers, "at least one (title, raster, label, log) layer")
    shape = np.asarray(layers[0][1]).shape
    if len(shape) != 2 or any(np.asarray(a).shape != shape for _, a, _, _ in layers):
        raise InputError("layers", [np.asarray(a).shape for _, a, _, _ in layers], "2-D rasters of one shape")
    nrows, ncols = shape
    ext = (x0, x0 + ncols * dx, y0, y0 + nrows * dy)
    aspect = (ext[3] - ext[2]) / max(ext[1] - ext[0], 1e-9)
    plt = _plt()
    fig, axes = plt.subplots(len(layers), 1, figsize=(10, len(layers) * (10 * aspect + 1.2) + 0.3), squeeze=False)
    for ax, (title, data, label, log) in zip(axes[:, 0], layers):
        data = np.asarray(data, float)
        finite = data[np.isfinite(data) & (data > 0)]
        norm = LogNorm(vmin=finite.min(), vmax=finite.max()) if log and finite.size and finite.min() < finite.max() \
            else None
        im = ax.imshow(np.where(data > 0, data, np.nan) if log else data, origin="lower", extent=ext,
                       cmap="viridis", norm=norm, interpolation="nearest")
        fig.colorbar(im, ax=ax, label=label, shrink=0.9, pad=0.01)
        for c in contour:
            c = np.asarray(c, float)
            ax.plot(c[:, 0], c[:, 1], color="red", lw=1.0)
        for name, p in lines:
            p = np.asarray(p, float)
            ax.plot(p[:, 0], p[:, 1], color="blue", lw=1.3)
            ax.annotate(name, p[-1], color="blue", fontsize=7)
        if release is not None:
            rp = np.atleast_2d(np.asarray(release, float))
            ax.plot(rp[:, 0], rp[:, 1], "^", color="green", ms=5)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_aspect("equal")
        ax.set_title(f"{title} (red: {100 * level:g} % pass-frequency contour)", fontsize=9)
        ax.set_ylabel("y [m]")
    axes[-1, 0].set_xlabel("x [m]")
    fig.tight_layout()
    return _save(fig, plt, path)
