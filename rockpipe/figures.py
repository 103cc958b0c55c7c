"""Figures of the reference paper that no pipeline stage draws itself.

The stages draw their own figures (the calibration: Figure 6,
:func:`rockpipe.calibration.plot_comparison`; the bouncing model: Figures
7-9, :mod:`rockpipe.bouncing.plots`; a trajectory run: Figures 11-12,
:func:`rockpipe.trajectory.outputs.write_outputs`). This module adds the
soil-sample figures, from the files of a sample folder:

* :func:`plot_bed` -- the grains of a bed, one colour per grain (Figure 1,
  the clump assembly, on a clump sample);
* :func:`figure2_generation` -- the three stages of the generation
  (random start, deposit with the cut at H, settled sample; Figure 2);
* :func:`grading_curve` -- the mass passing against the equivalent radius
  (the grading curve of Figure 5a).

Each function returns a :class:`matplotlib.figure.Figure` and leaves saving
to the caller; :func:`save_figure` writes a PNG without the matplotlib
version stamp, so the same figure gives the same bytes (the docs build
checks this).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd

from .checks import check_range
from .errors import InputError

log = logging.getLogger(__name__)

#: Stage folders and files of a sample folder (see rockpipe.dem.sample.generate_sample).
GENERATION_FILES = {"random start": "deposit/input.data", "deposit": "deposit/deposit.data",
                    "settled sample": "bed.data"}


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    return plt


def equivalent_radii(atoms: pd.DataFrame, density: float) -> pd.Series:
    """Equivalent radius of every grain, sqrt(area / pi) with area = mass / rho.

    Parameters
    ----------
    atoms : DataFrame
        Discs of a bed (columns ``mol`` and ``mass`` [kg], as returned by
        :func:`rockpipe.dem.datafile.read_bed`).
    density : float
        Grain density rho [kg/m^3] of the unit-thickness (2D) grains.

    Returns
    -------
    Series
        R_eq [m] per grain, indexed by ``mol``.
    """
    check_range("density", density, 0.0, math.inf, low_open=True, high_open=True, unit="kg/m^3")
    area = atoms.groupby("mol")["mass"].sum() / density
    return np.sqrt(area / math.pi)


def mass_passing(radii, masses) -> tuple[np.ndarray, np.ndarray]:
    """Grading curve: fraction of the total mass in grains of radius <= r.

    Parameters
    ----------
    radii : array_like
        Equivalent grain radii [m].
    masses : array_like
        Grain masses [kg], same length.

    Returns
    -------
    r : ndarray
        Sorted radii [m].
    passing : ndarray
        Cumulative mass fraction [-] at each of ``r`` (the last is 1).
    """
    r = np.asarray(radii, dtype=float)
    m = np.asarray(masses, dtype=float)
    if r.shape != m.shape or r.size == 0:
        raise InputError("radii", r.shape, f"a non-empty array of the shape of masses {m.shape}")
    order = np.argsort(r, kind="stable")
    cum = np.cumsum(m[order])
    return r[order], cum / cum[-1]


def plot_bed(ax, atoms: pd.DataFrame, box=None, *, cmap: str = "tab20", title: str = "") -> None:
    """Draw the discs of a bed on ``ax``, one colour per grain (clump).

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        Target axes (aspect set to equal).
    atoms : DataFrame
        Columns ``mol``, ``x``, ``y``, ``radius`` [m].
    box : tuple of float, optional
        (xlo, xhi, ylo, yhi) [m]: the walls are drawn and the view set to it.
    cmap : str
        Colormap cycled over the grains.
    title : str
        Axes title.
    """
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    plt = _plt()
    colours = plt.get_cmap(cmap)
    n = getattr(colours, "N", 20)
    patches = [Circle((x, y), r) for x, y, r in atoms[["x", "y", "radius"]].to_numpy(float)]
    face = [colours(int(m) % n) for m in atoms["mol"]]
    ax.add_collection(PatchCollection(patches, facecolors=face, edgecolors="0.2", linewidths=0.3))
    if box is not None:
        xlo, xhi, ylo, yhi = box
        ax.plot([xlo, xlo, xhi, xhi], [yhi, ylo, ylo, yhi], color="k", lw=1.5)
        ax.set_xlim(xlo - 0.02 * (xhi - xlo), xhi + 0.02 * (xhi - xlo))
        ax.set_ylim(ylo - 0.02 * (yhi - ylo), yhi)
    else:
        ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)


def figure1_bed(folder: str | Path, *, title: str | None = None):
    """Figure 1: the grains of a settled sample (a clump assembly on a clump sample).

    Parameters
    ----------
    folder : path
        A sample folder written by :func:`rockpipe.dem.sample.generate_sample`.
    title : str, optional
        Figure title (default: shape, porosity and grain count of the sample).

    Returns
    -------
    matplotlib.figure.Figure
    """
    from .dem.datafile import read_bed
    from .dem.sample import Sample

    sample = Sample.load(folder)
    atoms, box = read_bed(sample.bed_file)
    plt = _plt()
    width = box[1] - box[0]
    fig, ax = plt.subplots(figsize=(min(14.0, 2.0 + 0.9 * width), 4.2), constrained_layout=True)
    plot_bed(ax, atoms, (box[0], box[1], box[2], max(sample.depth * 1.05, atoms["y"].max())))
    s = sample.settings
    ax.set_title(title if title is not None else
                 f"{s.grain_shape} sample: {sample.n_grains} grains ({sample.n_discs} discs), "
                 f"porosity {sample.porosity:.3f}, H = {s.depth:.2f} m, seed {s.seed}")
    return fig


def figure2_generation(folder: str | Path):
    """Figure 2: sample generation, from the random start to the settled sample.

    Three panels from the files the generation keeps: the non-overlapping
    random start (``deposit/input.data``), the deposit at rest with the cut
    at depth H (``deposit/deposit.data``; every grain with a disc centre
    above H is removed) and the sample settled again (``bed.data``).

    Parameters
    ----------
    folder : path
        A sample folder written by :func:`rockpipe.dem.sample.generate_sample`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from .dem.datafile import read_bed
    from .dem.sample import Sample

    folder = Path(folder)
    sample = Sample.load(folder)
    stages = {name: read_bed(folder / rel) for name, rel in GENERATION_FILES.items()}
    top = max(float((a["y"] + a["radius"]).max()) for a, _ in stages.values())
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 5.5), sharey=True, constrained_layout=True)
    for ax, (name, (atoms, box)) in zip(axes, stages.items()):
        plot_bed(ax, atoms, (box[0], box[1], box[2], top * 1.03), title=f"{name} ({atoms['mol'].nunique()} grains)")
        if name == "deposit":
            ax.axhline(sample.settings.depth, color="crimson", ls="--", lw=1.2, label="cut at H = 12.5 R_m")
            ax.legend(loc="upper right", fontsize=8)
    for ax in axes[1:]:
        ax.set_ylabel("")
    fig.suptitle(f"Sample generation by gravity deposition (generation friction "
                 f"{sample.settings.generation_friction_deg:g} deg; final porosity {sample.porosity:.3f})")
    return fig


def grading_curve(folders, labels=None):
    """Grading curves (mass passing against equivalent radius) of samples.

    Parameters
    ----------
    folders : list of path
        Sample folders.
    labels : list of str, optional
        One legend entry per folder (default: shape and seed).

    Returns
    -------
    matplotlib.figure.Figure
        With the target bounds r_min, r_max of the first sample's grading.
    """
    from .dem.datafile import read_bed
    from .dem.sample import Sample

    folders = [Path(f) for f in folders]
    if not folders:
        raise InputError("folders", folders, "at least one sample folder")
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    for i, folder in enumerate(folders):
        sample = Sample.load(folder)
        atoms, _ = read_bed(sample.bed_file)
        rho = sample.settings.contact.density
        radii = equivalent_radii(atoms, rho)
        masses = atoms.groupby("mol")["mass"].sum().loc[radii.index]
        r, passing = mass_passing(radii.to_numpy(), masses.to_numpy())
        label = labels[i] if labels else f"{sample.settings.grain_shape}, seed {sample.settings.seed}"
        ax.step(r, passing, where="post", label=f"{label} ({len(r)} grains)")
    r_min, r_max = Sample.load(folders[0]).settings.radius_bounds
    for r in (r_min, r_max):
        ax.axvline(r, color="0.5", ls=":", lw=1)
    ax.set_xlabel("equivalent grain radius $R_{eq}$ [m]")
    ax.set_ylabel("mass passing [-]")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"Grading curve (target: radii uniform in [{r_min:.3f}, {r_max:.3f}] m)")
    return fig


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` as a PNG without the version stamp and close it.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    path : path
        Output file (parent folders created).
    dpi : int
        Resolution [dots per inch].

    Returns
    -------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, metadata={"Software": None})  # same figure, same bytes
    _plt().close(fig)
    return path


__all__ = ["GENERATION_FILES", "equivalent_radii", "figure1_bed", "figure2_generation", "grading_curve",
           "mass_passing", "plot_bed", "save_figure"]
