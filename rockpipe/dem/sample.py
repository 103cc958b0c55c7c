"""Soil sample generation by gravity deposition, and loading samples back.

A sample folder holds the rendered deck, the LAMMPS log, the initial
layout, the settled bed (``bed.data``) and ``sample.json``: the settings,
what was measured (2D porosity, grain count, mass ratio, depth), the time
step, the impact points, the engine and the deck's hash.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..checks import check_range
from ..engine import Engine, find_engine, run_and_check
from ..errors import InputError, SampleError
from ..parsing import read_key_values
from ..rundir import RunFolder
from ..templates import deck_hash, render
from . import geometry
from .datafile import read_bed, write_bed, write_rigid_bodies
from .settings import RollingResistance, SampleSettings

log = logging.getLogger(__name__)

GRAVITY = 9.81  # [m/s^2]
SAMPLE_FILE = "sample.json"
BED_FILE = "bed.data"
#: Rigid-body properties of a clump bed (fix rigid/small infile).
RIGID_FILE = "bed.rigid"
#: Minimum distance between two impact points [m] (paper 2.1: d_i = 0.05 m).
MIN_POINT_SPACING = 0.05
#: Share of the width kept free of impact points on each side (wall effects).
WALL_MARGIN = 0.2
#: Tsuji damping input during deposition only: the pile must come to rest.
GENERATION_DAMPING = 0.5
#: Settled depth aimed at before the cut, as a multiple of H.
OVERFILL = 1.2
#: Atom types: mobile soil grains, the boulder, frozen bedrock grains.
SOIL_TYPE, BOULDER_TYPE, BEDROCK_TYPE = 1, 2, 3
#: Clump beds stop settling when the largest disc speed, averaged over the
#: last CLUMP_CHECK_EVERY steps, falls below this fraction of sqrt(g R_m) [-]
#: (0.05: 0.086 m/s for R_m = 0.3 m, under 1 % of the impact speeds). The
#: kinetic-energy rule of disc beds never fires for rigid clumps: the
#: per-disc spins that erotate/sphere sums (set by fix rigid/small) burst to
#: 10-100 J while the discs' in-plane kinetic energy is below 1 J, so every
#: stage ran to max_settle_time (measured on a 20 R_m bed, docs/dem.md).
CLUMP_SETTLE_SPEED_RATIO = 0.05
#: Steps between two settling checks, and the averaging window of the clump rule.
CLUMP_CHECK_EVERY = 500
#: Clump stages run at least this many free-fall times sqrt(H/g) before the
#: speed rule may stop them (the grains of a new layout start at rest).
CLUMP_MIN_FALL_TIMES = 1.0


def draw_grains(settings: SampleSettings, n: int, rng: np.random.Generator) -> list[tuple[float, np.ndarray]]:
    """Draw ``n`` grains: equivalent radius uniform in [r_min, r_max].

    Returns (area, discs) pairs, the discs centred on the grain and
    randomly oriented for clumps.
    """
    r_min, r_max = settings.radius_bounds
    radii = rng.uniform(r_min, r_max, size=n)
    grains = []
    if settings.grain_shape == "disc":
        for r in radii:
            grains.append((math.pi * r * r, np.array([[0.0, 0.0, r]])))
        return grains
    lo, hi = settings.aspect_ratio_range
    aspects = rng.uniform(lo, hi, size=n)
    angles = rng.uniform(0.0, math.pi, size=n)
    for r, aspect, theta in zip(radii, aspects, angles):
        discs, area = geometry.clump_discs(float(r), float(aspect))
        c, s = math.cos(theta), math.sin(theta)
        rotated = discs.copy()
        rotated[:, 0] = c * discs[:, 0] - s * discs[:, 1]
        rotated[:, 1] = s * discs[:, 0] + c * discs[:, 1]
        grains.append((area, rotated))
    return grains


def expected_grain_count(settings: SampleSettings, porosity_guess: float = 0.18) -> int:
    """Grains needed to fill the box to OVERFILL * H [-]."""
    r_min, r_max = settings.radius_bounds
    mean_area = math.pi * (r_min ** 2 + r_min * r_max + r_max ** 2) / 3.0
    return int(math.ceil(settings.width * settings.depth * OVERFILL * (1 - porosity_guess) / mean_area))


def initial_layout(settings: SampleSettings, rng: np.random.Generator) -> tuple[pd.DataFrame, float]:
    """Non-overlapping random start: one grain per cell of a jittered grid.

    Returns the atoms table (id, mol, x, y, radius, mass) and the top of
    the layout [m].
    """
    n = expected_grain_count(settings)
    grains = draw_grains(settings, n, rng)
    reach = max(float(np.max(np.hypot(d[:, 0], d[:, 1]) + d[:, 2])) for _, d in grains)
    cell = 2.0 * reach * 1.05
    per_row = int(settings.width // cell)
    if per_row < 1:
        raise InputError("width_ratio", settings.width_ratio, "wide enough for one grain per row")
    rows = []
    atom_id = 0
    density = settings.contact.density
    for k, (area, discs) in enumerate(grains):
        row, col = divmod(k, per_row)
        free = cell / 2.0 - float(np.max(np.hypot(discs[:, 0], discs[:, 1]) + discs[:, 2]))
        jitter = rng.uniform(-free, free, size=2) * 0.9
        cx = (col + 0.5) * cell + (settings.width - per_row * cell) / 2.0 + jitter[0]
        cy = (row + 0.5) * cell + jitter[1]
        disc_area = float(np.sum(math.pi * discs[:, 2] ** 2))
        for dx, dy, r in discs:
            atom_id += 1
            # each disc's share of the grain's mass rho * area (unit thickness)
            rows.append((atom_id, k + 1, cx + dx, cy + dy, r, density * area * (math.pi * r * r) / disc_area))
    atoms = pd.DataFrame(rows, columns=["id", "mol", "x", "y", "radius", "mass"])
    top = (n // per_row + 1) * cell
    return atoms, top


def grain_table(atoms: pd.DataFrame) -> pd.DataFrame:
    """One row per grain (molecule): mass [kg], centre of mass [m], disc count."""
    g = atoms.assign(mx=atoms["mass"] * atoms["x"], my=atoms["mass"] * atoms["y"]).groupby("mol")
    table = pd.DataFrame({"mass": g["mass"].sum(), "n_discs": g.size()})
    table["x"] = g["mx"].sum() / table["mass"]
    table["y"] = g["my"].sum() / table["mass"]
    return table


def choose_impact_points(width: float, n_points: int) -> np.ndarray:
    """``n_points`` evenly spaced abscissae [m] away from the side walls."""
    x0, x1 = WALL_MARGIN * width, (1 - WALL_MARGIN) * width
    points = np.linspace(x0, x1, n_points)
    if n_points > 1 and points[1] - points[0] < MIN_POINT_SPACING:
        # the spacing test decides (as always); min() keeps the bound below n_points when rounding puts
        # the spacing a hair under MIN_POINT_SPACING at n_points == most, so that the check still fails
        most = min(int((x1 - x0) / MIN_POINT_SPACING) + 1, n_points - 1)
        check_range("n_points", n_points, 1, most, integer=True,
                    note=f"on a {width:g} m wide sample, points at least {MIN_POINT_SPACING} m apart")
    return points


@dataclass
class Sample:
    """A generated soil sample, as stored in its folder.

    Attributes
    ----------
    folder : Path
        The sample folder.
    settings : SampleSettings
        How it was generated.
    porosity : float
        Measured 2D porosity [-].
    n_grains, n_discs : int
        Grains (clumps count once) and discs in the bed.
    mass_ratio : float
        Measured m_max / m_min of the grains [-].
    depth : float
        Measured height of the highest grain top [m].
    timestep : float
        Time step used, from the Rayleigh time of the smallest disc [s].
    impact_points : ndarray
        Abscissae of the impact points [m].
    metadata : dict
        Engine, versions, deck hash, seed.
    """

    folder: Path
    settings: SampleSettings
    porosity: float
    n_grains: int
    n_discs: int
    mass_ratio: float
    depth: float
    timestep: float
    impact_points: np.ndarray
    metadata: dict = field(default_factory=dict)
    _bed: tuple | None = field(default=None, repr=False, compare=False)

    @property
    def bed_file(self) -> Path:
        return self.folder / BED_FILE

    def _read_bed(self) -> tuple:
        if self._bed is None:  # read once: every impact of a campaign needs it
            self._bed = read_bed(self.bed_file)
        return self._bed

    def bed(self) -> pd.DataFrame:
        """The settled grains' discs (id, mol, x, y, radius, mass, velocities)."""
        return self._read_bed()[0].copy()

    def rigid_file(self) -> Path:
        """The clumps' masses, centres and slab inertias for ``fix rigid/small``.

        Written at generation; rebuilt from the bed if a folder lacks it.
        """
        path = self.folder / RIGID_FILE
        if not path.is_file():
            write_rigid_bodies(path, mobile_grains(self._read_bed()[0]), self.settings.contact.density)
        return path

    def box(self) -> tuple[float, float, float, float]:
        return self._read_bed()[1]

    def to_dict(self) -> dict:
        return {
            "settings": self.settings.to_dict(), "porosity": self.porosity, "n_grains": self.n_grains,
            "n_discs": self.n_discs, "mass_ratio": self.mass_ratio, "depth": self.depth,
            "timestep": self.timestep, "impact_points": [float(x) for x in self.impact_points],
            "metadata": self.metadata,
        }

    @classmethod
    def load(cls, folder: str | Path) -> "Sample":
        """Load a sample folder; :class:`SampleError` if missing or corrupt."""
        folder = Path(folder)
        summary = folder / SAMPLE_FILE
        if not folder.is_dir():
            raise SampleError(f"sample folder {folder} does not exist; create one with 'rockpipe dem sample'")
        if not summary.is_file():
            raise SampleError(f"{folder} is not a sample folder: {SAMPLE_FILE} is missing")
        try:
            data = json.loads(summary.read_text())
            sample = cls(folder=folder, settings=SampleSettings.from_dict(data["settings"]),
                         porosity=float(data["porosity"]), n_grains=int(data["n_grains"]),
                         n_discs=int(data["n_discs"]), mass_ratio=float(data["mass_ratio"]),
                         depth=float(data["depth"]), timestep=float(data["timestep"]),
                         impact_points=np.asarray(data["impact_points"], dtype=float),
                         metadata=dict(data.get("metadata", {})))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise SampleError(f"{summary} is corrupt ({type(exc).__name__}: {exc})") from None
        if not sample.bed_file.is_file():
            raise SampleError(f"sample {folder} is incomplete: {BED_FILE} is missing")
        return sample


def measure(atoms: pd.DataFrame, settings: SampleSettings) -> dict:
    """Porosity, grain count, mass ratio and depth of a settled bed."""
    grains = grain_table(atoms)
    tops = atoms["y"] + atoms["radius"]
    r_max = settings.radius_bounds[1]
    # Porosity window: clear of the side walls and of the rough top layer.
    window = (2 * r_max, settings.width - 2 * r_max, 0.0, float(settings.depth - 2 * r_max))
    resolution = settings.radius_bounds[0] / 15.0
    return {
        "porosity": geometry.porosity_2d(atoms["x"], atoms["y"], atoms["radius"], window, resolution),
        "porosity_window": list(window),
        "n_grains": int(len(grains)),
        "n_discs": int(len(atoms)),
        "mass_ratio": float(grains["mass"].max() / grains["mass"].min()),
        "depth": float(tops.max()),
    }


def generate_sample(settings: SampleSettings, folder: str | Path, *, engine: str | Engine | None = None,
                    n_points: int = 100) -> Sample:
    """Generate a soil sample by gravity deposition into ``folder``.

    Parameters
    ----------
    settings : SampleSettings
        Validated here; an :class:`InputError` names a bad parameter.
    folder : path
        Created if needed; receives the deck, log, bed and ``sample.json``.
    engine : str or Engine, optional
        See :func:`rockpipe.engine.find_engine`.
    n_points : int
        Number of impact points to lay out on the surface.
    """
    settings.validate()
    check_range("n_points", n_points, 1, integer=True)
    points = choose_impact_points(settings.width, n_points)
    engine = find_engine(engine)
    folder = RunFolder.create(folder)
    rng = np.random.default_rng(settings.seed)
    atoms, top = initial_layout(settings, rng)
    dt = settings.timestep(float(atoms["radius"].min()))
    box = (0.0, settings.width, 0.0, top * 1.05)
    m_mean = settings.contact.density * math.pi * settings.mean_radius ** 2
    threshold = settings.settle_energy_ratio * int(atoms["mol"].nunique()) * m_mean * GRAVITY * settings.mean_radius
    log.info("generating a %s sample in %s (%d grains, dt = %.3g s)", settings.grain_shape, folder.path,
             atoms["mol"].nunique(), dt)
    # Stage 1: deposition from the random start. Stage 2: the deposit cut
    # to depth H (whole grains above it removed) settles again.
    deposit = _settle(engine, RunFolder.create(folder.file("deposit")), atoms, box, settings, dt, threshold,
                      folder.file("deposit") / "deposit.data")
    deposited, _ = read_bed(deposit["output"])
    kept = cut_to_depth(deposited, settings.depth)
    settle = _settle(engine, RunFolder.create(folder.file("settle")), kept, box, settings, dt, threshold,
                     folder.file(BED_FILE))
    bed, bed_box = read_bed(folder.file(BED_FILE))
    if settings.bedrock_depth_ratio is not None:
        bed = freeze_bedrock(bed, settings.bedrock_depth_ratio * settings.mean_radius, settings.width)
        write_bed(folder.file(BED_FILE), bed, bed_box, n_types=3, velocities=True)
    if settings.grain_shape == "clump":
        write_rigid_bodies(folder.file(RIGID_FILE), mobile_grains(bed), settings.contact.density)
    measured = measure(bed, settings)
    if measured["depth"] < 0.8 * settings.depth:
        raise SampleError(f"the settled sample is {measured['depth']:.3f} m deep, short of H = "
                          f"{settings.depth:.3f} m: increase OVERFILL or check the deposition")
    if settings.bedrock_depth_ratio is not None:
        measured["n_frozen_grains"] = int(bed.loc[bed["type"] == BEDROCK_TYPE, "mol"].nunique())
    metadata = {
        **engine.describe(), "log_version": settle["report"].version, "rockpipe_version": __version__,
        "deck_sha256": deck_hash(settle["deck"]), "deposit_deck_sha256": deck_hash(deposit["deck"]),
        "seed": settings.seed, "settled": settle["stopped"],
        "deposit_steps": deposit["steps"], "settle_steps": settle["steps"],
        "final_kinetic_energy": settle["final_ke"], "ke_threshold": threshold,
        "porosity_window": measured.pop("porosity_window"),
    }
    if settings.grain_shape == "clump":
        metadata.update(settle_rule="largest disc speed", speed_threshold=clump_settle_speed(settings),
                        deposit_stopped=deposit["stopped"])
    if "n_frozen_grains" in measured:
        metadata["n_frozen_grains"] = measured.pop("n_frozen_grains")
    sample = Sample(folder=folder.path, settings=settings, timestep=dt, impact_points=points,
                    metadata=metadata, **measured)
    folder.write_json(SAMPLE_FILE, sample.to_dict())
    return sample


def mean_surface_level(atoms: pd.DataFrame, width: float, n: int = 400) -> float:
    """Mean height [m] of the top of the grains over the width clear of the walls."""
    xs = np.linspace(WALL_MARGIN * width, (1 - WALL_MARGIN) * width, n)
    return float(np.mean(geometry.surface_height(xs, atoms["x"], atoms["y"], atoms["radius"])))


def mobile_grains(atoms: pd.DataFrame) -> pd.DataFrame:
    """The atoms that move during an impact (everything but frozen bedrock)."""
    if "type" not in atoms.columns:
        return atoms
    return atoms[atoms["type"] != BEDROCK_TYPE]


def freeze_bedrock(atoms: pd.DataFrame, layer_depth: float, width: float) -> pd.DataFrame:
    """Turn the grains deeper than ``layer_depth`` [m] below the surface into bedrock.

    A grain (a whole clump) whose centre of mass lies more than
    ``layer_depth`` below :func:`mean_surface_level` gets atom type
    :data:`BEDROCK_TYPE` and zero velocity: the impact decks integrate only
    type 1, so these grains form a rigid, rough base under a granular layer
    of thickness ``layer_depth``. Positions are not changed.
    """
    level = mean_surface_level(atoms, width)
    grains = grain_table(atoms)
    deep = grains.index[grains["y"] < level - layer_depth]
    out = atoms.copy()
    frozen = out["mol"].isin(deep)
    out["type"] = np.where(frozen, BEDROCK_TYPE, out.get("type", SOIL_TYPE))
    for column in ("vx", "vy", "omegaz"):
        if column in out.columns:
            out.loc[frozen, column] = 0.0
    return out


def with_bedrock(sample: Sample, bedrock_depth_ratio: float, folder: str | Path) -> Sample:
    """A copy of ``sample`` in ``folder`` with bedrock under a layer d = ratio x R_m.

    The same bed as :func:`generate_sample` with
    ``SampleSettings.bedrock_depth_ratio`` would give for the same settings
    and seed (freezing happens after the last settling), without running
    the deposition again: the surface is the parent's, grain for grain.
    """
    settings = SampleSettings.from_dict({**sample.settings.to_dict(), "bedrock_depth_ratio": bedrock_depth_ratio})
    settings.validate()
    if sample.settings.bedrock_depth_ratio is not None:
        raise InputError("sample", str(sample.folder), "a sample without bedrock")
    run = RunFolder.create(folder)
    bed, box = read_bed(sample.bed_file)
    bed = freeze_bedrock(bed, bedrock_depth_ratio * settings.mean_radius, settings.width)
    write_bed(run.file(BED_FILE), bed, box, n_types=3, velocities=True)
    if settings.grain_shape == "clump":
        write_rigid_bodies(run.file(RIGID_FILE), mobile_grains(bed), settings.contact.density)
    metadata = {**sample.metadata, "parent_sample": str(sample.folder),
                "n_frozen_grains": int(bed.loc[bed["type"] == BEDROCK_TYPE, "mol"].nunique())}
    derived = Sample(folder=run.path, settings=settings, porosity=sample.porosity, n_grains=sample.n_grains,
                     n_discs=sample.n_discs, mass_ratio=sample.mass_ratio, depth=sample.depth,
                     timestep=sample.timestep, impact_points=sample.impact_points.copy(), metadata=metadata)
    run.write_json(SAMPLE_FILE, derived.to_dict())
    return derived


def cut_to_depth(atoms: pd.DataFrame, depth: float) -> pd.DataFrame:
    """Remove every grain with a disc centre above ``depth`` [m] (whole clumps)."""
    above = atoms.loc[atoms["y"] > depth, "mol"].unique()
    return atoms[~atoms["mol"].isin(above)].reset_index(drop=True)


def generation_rolling(settings: SampleSettings) -> str:
    """The ``rolling sds`` clause of the deposition contact law ('' for none)."""
    if settings.generation_rolling_friction <= 0.0:
        return ""
    r = RollingResistance(friction=settings.generation_rolling_friction)
    return f" rolling sds {float(r.stiffness)!r} {float(r.damping)!r} {float(r.friction)!r}"


def _settle(engine: Engine, run: RunFolder, atoms: pd.DataFrame, box: tuple, settings: SampleSettings,
            dt: float, threshold: float, output: Path) -> dict:
    """Run one settling stage on ``atoms``; the settled bed goes to ``output``."""
    write_bed(run.file("input.data"), atoms, box)
    c = settings.contact
    values = {
        "input_data": run.file("input.data"), "bed_data": output,
        "skin": 0.3 * settings.radius_bounds[0], "timestep": dt,
        "youngs_modulus": c.youngs_modulus, "poisson_ratio": c.poisson_ratio,
        "generation_damping": GENERATION_DAMPING,
        "generation_mu": math.tan(math.radians(settings.generation_friction_deg)),
        "generation_rolling": generation_rolling(settings),
        "width": settings.width, "check_every": CLUMP_CHECK_EVERY, "thermo_every": 5000,
        "max_steps": int(settings.max_settle_time / dt),
    }
    if settings.grain_shape == "disc":
        # the kinetic-energy rule; this branch renders the deck discs always had
        values.update(integrator="fix             integrate all nve/sphere disc", thermo_extra="",
                      settle_measure="v_ke_total", settle_threshold=threshold, min_steps=int(0.05 / dt))
    else:  # the clumps' slab inertia, for their current positions, and the speed rule
        rigid = write_rigid_bodies(run.file("input.rigid"), atoms, c.density)
        values.update(integrator=clump_integrator(rigid), thermo_extra=" c_disc_speed_max",
                      settle_measure="f_disc_speed_avg", settle_threshold=clump_settle_speed(settings),
                      min_steps=clump_min_steps(settings, dt))
    deck = render("settle.lmp", values)
    run.write_deck(deck)
    report = run_and_check(engine, run)
    keys = read_key_values(run.log)
    steps = keys.get("steps")
    final_ke = float(keys.get("final_ke", math.inf))
    # a stage stopped by its rule halts before max_steps; one that ran out of time did not
    stopped = steps is not None and int(steps) < values["max_steps"]
    return {"deck": deck, "report": report, "output": output, "steps": steps, "final_ke": final_ke,
            "stopped": bool(stopped if settings.grain_shape == "clump" else final_ke < threshold)}


def clump_settle_speed(settings: SampleSettings) -> float:
    """Largest disc speed [m/s] below which a clump bed counts as settled.

    :data:`CLUMP_SETTLE_SPEED_RATIO` x sqrt(g R_m).
    """
    return CLUMP_SETTLE_SPEED_RATIO * math.sqrt(GRAVITY * settings.mean_radius)


def clump_min_steps(settings: SampleSettings, dt: float) -> int:
    """Steps [-] a clump stage runs before the speed rule may stop it: CLUMP_MIN_FALL_TIMES sqrt(H/g)."""
    return int(CLUMP_MIN_FALL_TIMES * math.sqrt(settings.depth / GRAVITY) / dt)


def clump_integrator(rigid: Path) -> str:
    """Deck lines of a clump stage: fix rigid/small and the averaged largest disc speed.

    The discs' velocities include each body's rotation, so their largest
    in-plane speed, averaged over the last :data:`CLUMP_CHECK_EVERY` steps
    (one value every 10 steps), measures the motion of the bed itself.
    """
    n_repeat = CLUMP_CHECK_EVERY // 10
    return "\n".join([
        f"fix             integrate all rigid/small molecule infile {rigid}",
        "# clumps: settled when the largest disc speed, averaged over the last check",
        "# interval, is small (the kinetic energy with per-disc spins never is)",
        "variable        disc_speed atom sqrt(vx*vx+vy*vy)",
        "compute         disc_speed_max all reduce max v_disc_speed",
        f"fix             disc_speed_avg all ave/time 10 {n_repeat} {CLUMP_CHECK_EVERY} c_disc_speed_max",
    ])
