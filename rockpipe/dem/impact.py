"""One boulder impact on a soil sample, and the analysis of its trajectory.

The reflected generalized velocity V_re = (v_x, v_y, R_b omega) is taken
when the normal (vertical) velocity of the boulder reaches its maximum
after the first contact, which is normally just after the last contact
(paper section 2.1).
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..checks import check_range
from ..engine import Engine, find_engine, run_and_check
from ..errors import EngineError, InputError
from ..parsing import read_dump, read_key_values
from ..rundir import RunFolder
from ..templates import deck_hash, render
from . import geometry
from .sample import GRAVITY, Sample
from .settings import ContactLaw, ImpactSettings

log = logging.getLogger(__name__)

DUMP_FILE = "boulder.dump"
RESULT_FILE = "impact.json"

#: Run outcomes recorded in ``ImpactResult.status``.
STATUS_OK = "ok"                  # the boulder left the soil
STATUS_STUCK = "stuck"            # still in contact at the time limit
STATUS_NO_CONTACT = "no_contact"  # never touched the soil (should not happen)


@dataclass(frozen=True)
class ImpactResult:
    """Outcome of one impact; velocities [m/s], times [s], lengths [m].

    Attributes
    ----------
    v_in : tuple of float
        Incident generalized velocity (v_x, v_y, R_b omega) [m/s].
    v_re : tuple of float
        Reflected generalized velocity at the maximum of v_y [m/s].
    contact_duration : float
        Time from the first to the last recorded contact [s].
    penetration : float
        Depth the boulder's centre sank below its height at first contact [m].
    n_contact_phases : int
        Separate periods of contact with the soil (1 for a clean bounce).
    max_contacts : int
        Largest number of grains touched at once.
    status : str
        ``"ok"``, ``"stuck"`` or ``"no_contact"``.
    """

    x: float
    radius: float
    speed: float
    angle_deg: float
    spin: float
    v_in: tuple[float, float, float]
    v_re: tuple[float, float, float]
    contact_duration: float
    penetration: float
    n_contact_phases: int
    max_contacts: int
    status: str
    timestep: float
    steps: int
    metadata: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def contact_law_values(contact: ContactLaw) -> dict:
    """Deck values of a contact law (``pair_coeff`` and walls share them)."""
    if contact.restitution is None:
        damping_model, damping_value = "viscoelastic", 0.0  # no viscous damping at all
    else:
        damping_model, damping_value = "coeff_restitution", contact.restitution
    rolling = ""
    if contact.rolling is not None:
        r = contact.rolling
        rolling = f" rolling sds {float(r.stiffness)!r} {float(r.damping)!r} {float(r.friction)!r}"
    return {"youngs_modulus": contact.youngs_modulus, "poisson_ratio": contact.poisson_ratio,
            "mu": contact.friction_coefficient, "damping_model": damping_model,
            "damping_value": damping_value, "rolling": rolling}


def start_position(bed: pd.DataFrame, x_target: float, radius: float, angle_deg: float,
                   gap: float) -> tuple[float, float]:
    """Boulder centre [m] a distance ``gap`` before its first contact.

    The boulder's path is the straight line of direction (sin a, -cos a)
    through (x_target, surface(x_target) + R_b); the first grain it would
    touch on that line (which may shadow the target) sets the contact.
    """
    alpha = math.radians(angle_deg)
    direction = (math.sin(alpha), -math.cos(alpha))
    top = float(geometry.surface_height(x_target, bed["x"], bed["y"], bed["radius"]))
    if not math.isfinite(top):
        raise InputError("x", x_target, "a point above the soil surface")
    aim = (x_target, top + radius)
    back = 4.0 * radius + 4.0 * float(bed["radius"].max())
    origin = (aim[0] - direction[0] * back, aim[1] - direction[1] * back)
    t = geometry.first_contact_distance(origin, direction, bed["x"], bed["y"], bed["radius"], radius)
    if not math.isfinite(t):  # pragma: no cover - the aim point lies on a grain
        t = back
    t = max(t - gap, 0.0)
    return origin[0] + direction[0] * t, origin[1] + direction[1] * t


def analyse_trajectory(track: pd.DataFrame, radius: float, timestep: float, halted: bool, *,
                       dump: str | Path | None = None) -> dict:
    """Reflected velocity and contact measures from the boulder's dump.

    Parameters
    ----------
    track : DataFrame
        One row per dumped step with columns timestep, x, y, vx, vy,
        omegaz and c_n_contacts (the boulder only).
    radius : float
        Boulder radius R_b [m].
    timestep : float
        Time step [s].
    halted : bool
        Whether the deck stopped on its free-flight condition.
    dump : path, optional
        The dump file ``track`` was read from, named in the error when it is empty
        (its folder is given as the run folder).

    Raises
    ------
    EngineError
        ``track`` has no row: the engine dumped no step of the boulder.

    Examples
    --------
    >>> t = pd.DataFrame({"timestep": [0, 1, 2, 3, 4], "x": [0.0] * 5,
    ...                   "y": [1.0, 0.99, 0.98, 0.99, 1.0],
    ...                   "vx": [1.0, 0.9, 0.8, 0.7, 0.7], "vy": [-1.0, -0.5, 0.2, 0.6, 0.5],
    ...                   "omegaz": [0.0, 1.0, 2.0, 2.0, 2.0], "c_n_contacts": [0, 1, 1, 0, 0]})
    >>> r = analyse_trajectory(t, 0.5, 1e-3, True)
    >>> r["v_re"], r["n_contact_phases"], r["status"]
    ((0.7, 0.6, 1.0), 1, 'ok')
    """
    if track.empty:
        # frames with no atom parse to an empty table; without a row there is no velocity to report
        where = "the boulder dump" if dump is None else f"boulder dump {dump}"
        raise EngineError(f"{where} has no rows: expected one row of the boulder (columns timestep, x, y, vx, "
                          "vy, omegaz, c_n_contacts) per dumped step",
                          folder=None if dump is None else Path(dump).parent)
    contact = track["c_n_contacts"].to_numpy() > 0
    steps = track["timestep"].to_numpy()
    if not contact.any():
        last = track.iloc[-1]
        return {"v_re": (float(last["vx"]), float(last["vy"]), radius * float(last["omegaz"])),
                "contact_duration": 0.0, "penetration": 0.0, "n_contact_phases": 0, "max_contacts": 0,
                "status": STATUS_NO_CONTACT}
    first = int(np.argmax(contact))
    last = len(contact) - 1 - int(np.argmax(contact[::-1]))
    after = track.iloc[first:]
    peak = after.index[int(np.argmax(after["vy"].to_numpy()))]
    row = track.loc[peak]
    phases = int(np.count_nonzero(np.diff(contact.astype(int)) == 1) + (1 if contact[0] else 0))
    y_first = float(track["y"].iloc[first])
    return {
        "v_re": (float(row["vx"]), float(row["vy"]), radius * float(row["omegaz"])),
        "contact_duration": float((steps[last] - steps[first]) * timestep),
        "penetration": max(0.0, y_first - float(track["y"].iloc[first:last + 1].min())),
        "n_contact_phases": phases,
        "max_contacts": int(track["c_n_contacts"].max()),
        "status": STATUS_OK if halted else STATUS_STUCK,
    }


def clump_span(bed: pd.DataFrame) -> float:
    """Upper bound of the largest clump's span [m]: twice the farthest disc edge from its clump's centroid.

    ``fix rigid/small`` needs the ghost-atom cutoff to reach across a whole body, and LAMMPS's default
    (twice the largest radius plus the skin) does not always: a clump bed of L/w up to 4 failed every
    impact with "Rigid body extent 0.65674 > ghost atom cutoff 0.65672" (session 12). The impact deck of
    a clump bed sets ``comm_modify cutoff`` to this span plus the skin. 0 for a bed without ``mol``.
    """
    if "mol" not in bed or bed.empty:
        return 0.0
    xy = bed[["x", "y"]].to_numpy(float)
    centre = bed.groupby("mol")[["x", "y"]].transform("mean").to_numpy(float)
    edge = np.hypot(*(xy - centre).T) + bed["radius"].to_numpy(float)
    return float(2.0 * pd.Series(edge).groupby(bed["mol"].to_numpy()).max().max())


def impact_values(sample: Sample, settings: ImpactSettings, run: RunFolder,
                  bed: pd.DataFrame | None = None) -> tuple[dict, float]:
    """The deck values of an impact, and the impact point's abscissa [m]."""
    settings.validate()
    bed = sample.bed() if bed is None else bed
    if settings.x is not None:
        x = float(check_range("x", float(settings.x), 0.0, sample.settings.width, low_open=True, high_open=True,
                              unit="m", note="inside the sample"))
    else:
        n_points = len(sample.impact_points)
        check_range("point", settings.point, 0, n_points - 1, integer=True,
                    note=f"the index of one of the sample's {n_points} impact points")
        x = float(sample.impact_points[settings.point])
    radius = settings.radius_ratio * sample.settings.mean_radius
    bx, by = start_position(bed, x, radius, settings.angle_deg, settings.gap)
    vx, vy = settings.incident_velocity
    dt = sample.timestep * settings.timestep_scale
    top = float((bed["y"] + bed["radius"]).max())
    skin = 0.3 * float(bed["radius"].min())
    values = {
        "bed_data": sample.bed_file, "timestep": dt, "skin": skin,
        "width": sample.settings.width, "box_top": max(top + 4 * radius, by + 2 * radius) + 10.0,
        "boulder_x": bx, "boulder_y": by, "boulder_diameter": 2 * radius,
        "density": settings.contact.density, "vx": vx, "vy": vy, "omega": float(settings.spin),
        "soil_integrator": ("fix             move_soil soil nve/sphere disc"
                            if sample.settings.grain_shape == "disc"
                            else f"comm_modify     vel yes cutoff {clump_span(bed) + skin!r}\n"
                            "fix             move_soil soil rigid/small molecule infile "
                            f"{sample.rigid_file()}"),
        "output_every": settings.output_every, "vy_drop": GRAVITY * settings.free_flight,
        "dump_file": run.file(DUMP_FILE), "thermo_every": 1000,
        "max_steps": int(math.ceil(settings.max_time / dt)),
        **contact_law_values(settings.contact),
    }
    return values, x


def run_impact(sample: Sample | str | Path, settings: ImpactSettings, folder: str | Path, *,
               engine: str | Engine | None = None) -> ImpactResult:
    """Run one impact in its own folder and return its result.

    The folder keeps the deck, the log and the boulder's dump, so that
    :func:`load_impact` can re-parse it without rerunning.
    """
    sample = sample if isinstance(sample, Sample) else Sample.load(sample)
    run = RunFolder.create(folder)
    values, x = impact_values(sample, settings, run)
    deck = render("impact.lmp", values)
    run.write_deck(deck)
    engine = find_engine(engine)
    report = run_and_check(engine, run)
    metadata = {**engine.describe(), "log_version": report.version, "rockpipe_version": __version__,
                "deck_sha256": deck_hash(deck), "sample": str(sample.folder),
                "sample_porosity": sample.porosity, "settings": settings.to_dict()}
    result = _result_from_run(run, sample.settings.mean_radius * settings.radius_ratio, settings, x,
                              values["timestep"], metadata)
    run.write_json(RESULT_FILE, result.to_dict())
    return result


def _result_from_run(run: RunFolder, radius: float, settings: ImpactSettings, x: float, timestep: float,
                     metadata: dict) -> ImpactResult:
    keys = read_key_values(run.log)
    track = read_dump(run.file(DUMP_FILE))
    analysis = analyse_trajectory(track, radius, timestep, halted=float(keys.get("halted", 0)) > 0.5,
                                  dump=run.file(DUMP_FILE))
    vx, vy = settings.incident_velocity
    return ImpactResult(x=x, radius=radius, speed=settings.speed, angle_deg=settings.angle_deg,
                        spin=settings.spin, v_in=(vx, vy, radius * settings.spin),
                        timestep=timestep, steps=int(keys.get("final_step", track["timestep"].max())),
                        metadata=metadata, **analysis)


def load_impact(folder: str | Path) -> ImpactResult:
    """Re-parse a finished impact folder (deck, log and dump) without rerunning."""
    import json

    run = RunFolder(Path(folder).resolve())
    stored = json.loads(run.file(RESULT_FILE).read_text())
    settings = ImpactSettings(**{k: v for k, v in stored["metadata"]["settings"].items() if k != "contact"},
                              contact=ContactLaw.from_dict(stored["metadata"]["settings"]["contact"]))
    return _result_from_run(run, stored["radius"], settings, stored["x"], stored["timestep"],
                            stored["metadata"])
