"""Physics verification of the DEM contact: one disc hitting a flat wall.

Two families of cases run the real engine on ``lmp_inputs/wall_impact.lmp``
(2D, no gravity, a disc of unit thickness against ``fix wall/gran``) and
compare the dumped trajectory with closed forms:

* :func:`hertz_case`: a normal elastic impact against Hertz theory
  (:mod:`rockpipe.physics.hertz`): maximum overlap, peak force, contact
  duration and restitution.
* :func:`oblique_case`: the set-up of Chung & Ooi (2011) test 4 (constant
  speed 3.9 m/s, friction coefficient 0.092, various incidence angles)
  against the rigid-body impulse solution of gross sliding.

:func:`run_verification` runs them all; every case is a plain dict with the
keys ``case``, ``inputs``, ``measured``, ``expected``, ``relative_error``,
``tolerance`` and ``passed`` (JSON-serialisable floats), as printed by
``rockpipe dem verify --json``.

References
----------
Johnson, K. L. (1985). *Contact Mechanics*, section 11.4.
Chung, Y. C., & Ooi, J. Y. (2011). Benchmark tests for verifying discrete
element modelling codes at particle impact level. *Granular Matter*, 13,
643-656.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..checks import check_range
from ..engine import Engine, find_engine, run_and_check
from ..errors import RockpipeError
from ..parsing import read_dump, read_key_values
from ..physics import hertz
from ..rundir import RunFolder
from ..templates import render
from .impact import contact_law_values
from .settings import ContactLaw

TEMPLATE = "wall_impact.lmp"
DUMP_FILE = "disc.dump"

#: Time steps per (expected) contact duration; 2000 keeps every Hertz
#: quantity well within 1% (see tests/test_verify.py for the measured errors).
STEPS_PER_CONTACT = 2000
#: Steps of free flight before the contact.
APPROACH_STEPS = 20

#: Friction coefficient of Chung & Ooi (2011) test 4 (alumina on aluminium alloy).
CHUNG_OOI_FRICTION = 0.092
#: Impact speed of Chung & Ooi (2011) test 4 [m/s].
CHUNG_OOI_SPEED = 3.9

#: Relative tolerances of the comparisons [-].
HERTZ_TOLERANCE = {"mass": 1e-6, "max_overlap": 0.01, "peak_force": 0.01,
                   "contact_duration": 0.01, "restitution": 0.005}
OBLIQUE_TOLERANCE = {"restitution": 0.005, "tangential_velocity": 0.01, "spin": 0.01}

HERTZ_SPEEDS = (5.0, 10.0, 25.0)
OBLIQUE_ANGLES = (45.0, 60.0, 75.0)
GRANITE_RADIUS = 0.3


class VerificationError(RockpipeError):
    """A verification run cannot be analysed (e.g. the contact never ended)."""


def chung_ooi_contact(contact: ContactLaw | None = None) -> ContactLaw:
    """``contact`` (granite by default) with the friction of Chung & Ooi test 4, mu = 0.092."""
    contact = ContactLaw() if contact is None else contact
    return contact.with_friction(math.degrees(math.atan(CHUNG_OOI_FRICTION)))


# --------------------------------------------------------------------------
# Closed forms
# --------------------------------------------------------------------------

def wall_effective_modulus(contact: ContactLaw) -> float:
    """E* = E / (2 (1 - nu^2)) [Pa]: LAMMPS' particle-wall mixing of one material."""
    return float(hertz.effective_modulus(contact.youngs_modulus, contact.poisson_ratio))


def disc_mass(radius: float, contact: ContactLaw) -> float:
    """Mass rho pi R^2 [kg] of a disc of unit thickness."""
    return float(hertz.disc_mass(radius, contact.density))


def expected_hertz(radius: float, speed: float, contact: ContactLaw) -> dict:
    """Elastic Hertz impact of a disc on a rigid-mixing wall.

    Parameters
    ----------
    radius : float
        Disc radius R [m], also the effective radius against a plane.
    speed : float
        Normal approach speed [m/s].
    contact : ContactLaw
        Material of disc and wall.

    Returns
    -------
    dict
        ``max_overlap`` [m], ``peak_force`` [N], ``contact_duration`` [s].
    """
    args = (disc_mass(radius, contact), speed, wall_effective_modulus(contact), radius)
    return {"max_overlap": float(hertz.hertz_max_overlap(*args)),
            "peak_force": float(hertz.hertz_peak_force(*args)),
            "contact_duration": float(hertz.hertz_contact_duration(*args))}


def gross_sliding_angle(mu: float, restitution: float = 1.0,
                        inertia_factor: float = hertz.disc_inertia_factor()) -> float:
    """Smallest incidence angle [deg] (from the normal) of gross sliding, no initial spin.

    The contact slides during the whole impact when
    tan(alpha) >= (1 + 1/k) mu (1 + e), with k = I / (m R^2).

    Examples
    --------
    >>> round(gross_sliding_angle(0.092), 2)
    28.9
    """
    return math.degrees(math.atan((1.0 + 1.0 / inertia_factor) * mu * (1.0 + restitution)))


def sliding_rebound(v_t: float, v_n: float, spin: float, mu: float, restitution: float,
                    inertia_factor: float = hertz.disc_inertia_factor()) -> tuple[float, float]:
    """Rigid-body rebound of a disc sliding on a wall throughout the impact.

    Parameters
    ----------
    v_t, v_n : float
        Incident tangential (x) and normal (y, negative towards the wall
        y = 0 below the disc) velocities [m/s].
    spin : float
        Incident R omega_z [m/s], omega_z counter-clockwise positive (LAMMPS).
    mu : float
        Friction coefficient [-].
    restitution : float
        Normal coefficient of restitution e [-].
    inertia_factor : float
        k = I / (m R^2) [-]; 1/2 for a disc.

    Returns
    -------
    tuple of float
        (v_t_out, R omega_out) [m/s].

    Notes
    -----
    The contact point is at r = (0, -R) from the centre, so its slip
    velocity is u = v_t + omega_z R (omega_z x r = (omega_z R, 0)). Friction
    opposes the slip: F_t = -sign(u) mu F_n. Its torque about the centre is
    r x F = R F_t (z component), so I d(omega_z)/dt = R F_t. Integrating over
    the contact with the normal impulse J_n = m (1 + e) abs(v_n):

        v_t_out       = v_t       - sign(u) mu (1 + e) abs(v_n)
        R omega_out   = R omega_in - sign(u) mu (1 + e) abs(v_n) / k

    A disc moving in +x with no spin thus leaves spinning clockwise
    (omega_z < 0), as a ball rolls forward. The slip keeps its sign until
    the end, i.e. the contact slides throughout, when
    abs(u) >= (1 + 1/k) mu (1 + e) abs(v_n).

    Examples
    --------
    >>> v, w = sliding_rebound(1.0, -1.0, 0.0, 0.1, 1.0)
    >>> round(v, 6), round(w, 6)
    (0.8, -0.4)
    """
    impulse = mu * (1.0 + restitution) * abs(v_n)  # tangential impulse / m [m/s]
    sign = math.copysign(1.0, v_t + spin)
    return v_t - sign * impulse, spin - sign * impulse / inertia_factor


def is_gross_sliding(v_t: float, v_n: float, spin: float, mu: float, restitution: float,
                     inertia_factor: float = hertz.disc_inertia_factor()) -> bool:
    """Whether the slip u = v_t + R omega keeps its sign through the impact."""
    return abs(v_t + spin) >= (1.0 + 1.0 / inertia_factor) * mu * (1.0 + restitution) * abs(v_n)


# --------------------------------------------------------------------------
# Running the deck
# --------------------------------------------------------------------------

def choose_timestep(radius: float, normal_speed: float, contact: ContactLaw,
                    steps_per_contact: int = STEPS_PER_CONTACT) -> float:
    """Time step [s]: the elastic Hertz contact duration over ``steps_per_contact``."""
    return expected_hertz(radius, normal_speed, contact)["contact_duration"] / steps_per_contact


def wall_impact_values(radius: float, velocity: tuple[float, float], omega: float, timestep: float,
                       contact: ContactLaw, run: RunFolder,
                       steps_per_contact: int = STEPS_PER_CONTACT) -> dict:
    """Deck values of ``wall_impact.lmp``.

    Parameters
    ----------
    radius : float
        Disc radius [m].
    velocity : tuple of float
        Incident (v_x, v_y) [m/s], v_y < 0.
    omega : float
        Incident omega_z [rad/s].
    timestep : float
        Time step [s].
    contact : ContactLaw
        Contact law of disc and wall.
    run : RunFolder
        Where the dump is written.
    steps_per_contact : int
        Expected contact steps; the run lasts 1.5 times that after the approach.
    """
    vx, vy = velocity
    check_range("velocity[1]", vy, high=0.0, high_open=True, unit="m/s", note="a normal velocity towards the wall")
    gap = APPROACH_STEPS * abs(vy) * timestep
    steps = APPROACH_STEPS + int(math.ceil(1.5 * steps_per_contact)) + 20
    travel = (abs(vx) + abs(omega) * radius + abs(vy)) * steps * timestep
    half_width = 10.0 * radius + 2.0 * travel
    return {
        "box_xlo": -half_width, "box_xhi": half_width, "box_ylo": -radius,
        "box_yhi": 2.0 * radius + gap + half_width, "timestep": timestep, "skin": 0.1 * radius,
        "x0": 0.0, "y0": radius + gap, "diameter": 2.0 * radius, "density": contact.density,
        "vx": float(vx), "vy": float(vy), "omega": float(omega),
        "dump_file": run.file(DUMP_FILE), "thermo_every": steps, "steps": steps,
        **contact_law_values(contact),
    }


def run_wall_impact(values: dict, folder: str | Path,
                    engine: str | Engine | None = None) -> tuple[pd.DataFrame, dict]:
    """Render and run the deck in ``folder``; return the dump and the result lines."""
    run = RunFolder.create(folder)
    run.write_deck(render(TEMPLATE, values))
    run_and_check(find_engine(engine), run)
    return read_dump(run.file(DUMP_FILE)), read_key_values(run.log)


# --------------------------------------------------------------------------
# Measuring the dumped trajectory
# --------------------------------------------------------------------------

def _zero_crossing(t0: float, d0: float, t1: float, d1: float) -> float:
    """Time [s] where the overlap, linear between (t0, d0) and (t1, d1), is zero."""
    return t0 + (t1 - t0) * d0 / (d0 - d1)


def contact_window(track: pd.DataFrame, radius: float, timestep: float) -> tuple[int, int, float]:
    """First and last rows in contact and the contact duration [s].

    The duration runs from the first to the last step with overlap
    R - y > 0, each end refined by linear interpolation of the overlap's
    zero crossing (the overlap is linear in time there).

    Raises
    ------
    VerificationError
        If the disc never touched the wall, or touched it in the first or
        the last dumped step (the contact is not resolved).
    """
    overlap = radius - track["y"].to_numpy()
    time = track["timestep"].to_numpy() * timestep
    touching = np.flatnonzero(overlap > 0.0)
    if touching.size == 0:
        raise VerificationError("the disc never touched the wall")
    first, last = int(touching[0]), int(touching[-1])
    if first == 0 or last == len(overlap) - 1:
        raise VerificationError("the contact is not resolved within the dumped steps")
    start = _zero_crossing(time[first - 1], overlap[first - 1], time[first], overlap[first])
    end = _zero_crossing(time[last], overlap[last], time[last + 1], overlap[last + 1])
    return first, last, float(end - start)


def measure_impact(track: pd.DataFrame, radius: float, timestep: float) -> dict:
    """Contact measures and the rebound of the disc.

    Returns
    -------
    dict
        ``max_overlap`` [m] (R - min y), ``peak_force`` [N] (max f_y),
        ``contact_duration`` [s], ``restitution`` [-] (abs(v_y out) / abs(v_y in)),
        ``vx_in``, ``vy_in``, ``vx_out``, ``vy_out`` [m/s] and ``spin_in``,
        ``spin_out`` (R omega_z) [m/s]; "in" is the first dumped step,
        "out" the last one (in free flight).
    """
    _, _, duration = contact_window(track, radius, timestep)
    first, final = track.iloc[0], track.iloc[-1]
    return {
        "max_overlap": float(radius - track["y"].min()),
        "peak_force": float(track["fy"].max()),
        "contact_duration": duration,
        "restitution": float(abs(final["vy"]) / abs(first["vy"])),
        "vx_in": float(first["vx"]), "vy_in": float(first["vy"]),
        "vx_out": float(final["vx"]), "vy_out": float(final["vy"]),
        "spin_in": float(radius * first["omegaz"]), "spin_out": float(radius * final["omegaz"]),
    }


def compare(measured: dict, expected: dict, tolerance: dict) -> tuple[dict, bool]:
    """Relative errors abs(m - e) / abs(e) of the keys of ``expected``, and whether all pass."""
    errors = {key: float(abs(measured[key] - value) / abs(value)) for key, value in expected.items()}
    return errors, all(errors[key] <= tolerance[key] for key in expected)


def case_result(case: str, inputs: dict, measured: dict, expected: dict, tolerance: dict) -> dict:
    """One verification record; only the keys of ``expected`` are compared."""
    errors, passed = compare(measured, expected, tolerance)
    return {"case": case, "inputs": _floats(inputs), "measured": _floats(measured),
            "expected": _floats(expected), "relative_error": errors,
            "tolerance": {key: float(tolerance[key]) for key in expected}, "passed": bool(passed)}


def _floats(values: dict) -> dict:
    return {key: (float(v) if isinstance(v, (int, float, np.number)) and not isinstance(v, bool) else v)
            for key, v in values.items()}


# --------------------------------------------------------------------------
# The cases
# --------------------------------------------------------------------------

def hertz_case(radius: float, speed: float, *, contact: ContactLaw = ContactLaw(),
               engine: str | Engine | None = None, folder: str | Path,
               steps_per_contact: int = STEPS_PER_CONTACT) -> dict:
    """Normal impact of a disc on a wall, compared with elastic Hertz theory.

    Parameters
    ----------
    radius : float
        Disc radius R [m].
    speed : float
        Normal impact speed [m/s].
    contact : ContactLaw
        Contact law; the expectations are elastic, so a damped law
        (``restitution`` set) is reported as not passing.
    engine : str or Engine, optional
        See :func:`rockpipe.engine.find_engine`.
    folder : path
        Run folder (deck, log, dump).
    steps_per_contact : int
        Time steps per expected contact duration [-].

    Returns
    -------
    dict
        Verification record (see the module docstring). ``inputs`` holds
        radius [m], mass [kg], effective_modulus E* [Pa], effective_radius
        [m], speed [m/s], timestep [s]. Compared: mass [kg] (as LAMMPS set it),
        max_overlap [m], peak_force [N], contact_duration [s], restitution [-].
    """
    timestep = choose_timestep(radius, speed, contact, steps_per_contact)
    run = RunFolder.create(folder)
    values = wall_impact_values(radius, (0.0, -speed), 0.0, timestep, contact, run, steps_per_contact)
    track, keys = run_wall_impact(values, run.path, engine)
    mass = disc_mass(radius, contact)
    measured = {**measure_impact(track, radius, timestep), "mass": float(keys["mass"])}
    expected = {"mass": mass, **expected_hertz(radius, speed, contact), "restitution": 1.0}
    inputs = {"radius": radius, "mass": mass, "effective_modulus": wall_effective_modulus(contact),
              "effective_radius": radius, "speed": speed, "timestep": timestep,
              "steps": values["steps"], "contact_restitution": contact.restitution}
    return case_result(f"hertz R={radius:g} m v={speed:g} m/s", inputs, measured, expected,
                       HERTZ_TOLERANCE)


def oblique_case(angle_deg: float, *, speed: float = CHUNG_OOI_SPEED, radius: float = GRANITE_RADIUS,
                 contact: ContactLaw | None = None, engine: str | Engine | None = None,
                 folder: str | Path, steps_per_contact: int = STEPS_PER_CONTACT) -> dict:
    """Oblique impact in gross sliding (Chung & Ooi 2011, test 4).

    Parameters
    ----------
    angle_deg : float
        Incidence angle from the wall normal [deg]; must be in gross sliding.
    speed : float
        Impact speed [m/s] (3.9 in test 4).
    radius : float
        Disc radius [m]. The gross-sliding rebound does not depend on size
        or stiffness, so the granite disc replaces test 4's alumina sphere.
    contact : ContactLaw, optional
        Default: granite with mu = 0.092 (test 4), see :func:`chung_ooi_contact`.
    engine : str or Engine, optional
        See :func:`rockpipe.engine.find_engine`.
    folder : path
        Run folder.
    steps_per_contact : int
        Time steps per expected contact duration [-].

    Returns
    -------
    dict
        Verification record. Compared: restitution [-] (normal, vs the
        contact law's), tangential_velocity [m/s] (v_x out) and spin [m/s]
        (R omega_z out), the latter two against :func:`sliding_rebound`
        evaluated with the restitution measured in the run itself.

    Raises
    ------
    InputError
        If the angle is below the gross-sliding threshold (rounded up to 0.01 deg) or not below 90 deg.
    """
    contact = chung_ooi_contact() if contact is None else contact
    mu = contact.friction_coefficient
    e_law = 1.0 if contact.restitution is None else contact.restitution
    # the threshold rounded up to 0.01 deg, so that every accepted angle slides and the message stays short
    threshold = math.ceil(gross_sliding_angle(mu, e_law) * 100.0) / 100.0
    check_range("angle_deg", angle_deg, threshold, 90.0, high_open=True, unit="deg",
                note=f"gross sliding for mu = {mu:g}, e = {e_law:g}")
    v_t, v_n = speed * math.sin(math.radians(angle_deg)), -speed * math.cos(math.radians(angle_deg))
    timestep = choose_timestep(radius, abs(v_n), contact, steps_per_contact)
    run = RunFolder.create(folder)
    values = wall_impact_values(radius, (v_t, v_n), 0.0, timestep, contact, run, steps_per_contact)
    track, _ = run_wall_impact(values, run.path, engine)
    m = measure_impact(track, radius, timestep)
    v_out, spin_out = sliding_rebound(m["vx_in"], m["vy_in"], m["spin_in"], mu, m["restitution"])
    measured = {"restitution": m["restitution"], "tangential_velocity": m["vx_out"],
                "spin": m["spin_out"], "normal_velocity": m["vy_out"],
                "contact_duration": m["contact_duration"]}
    expected = {"restitution": e_law, "tangential_velocity": v_out, "spin": spin_out}
    inputs = {"angle_deg": angle_deg, "speed": speed, "radius": radius, "mu": mu,
              "tangential_speed": v_t, "normal_speed": abs(v_n), "timestep": timestep,
              "steps": values["steps"], "inertia_factor": hertz.disc_inertia_factor(),
              "gross_sliding_angle_deg": gross_sliding_angle(mu, m["restitution"])}
    return case_result(f"oblique {angle_deg:g} deg v={speed:g} m/s mu={mu:g}", inputs, measured,
                       expected, OBLIQUE_TOLERANCE)


def run_verification(folder: str | Path, engine: str | Engine | None = None) -> list[dict]:
    """Run every verification case, each in a subfolder of ``folder``.

    Cases: Hertz normal impacts of a granite disc R = 0.3 m at 5, 10 and
    25 m/s; Chung & Ooi test 4 oblique impacts at 45, 60 and 75 deg.

    Returns
    -------
    list of dict
        One verification record per case (see the module docstring).
    """
    engine = find_engine(engine)
    root = Path(folder)
    results = [hertz_case(GRANITE_RADIUS, v, engine=engine, folder=root / f"hertz_v{v:g}")
               for v in HERTZ_SPEEDS]
    results += [oblique_case(a, engine=engine, folder=root / f"oblique_{a:g}deg")
                for a in OBLIQUE_ANGLES]
    return results
