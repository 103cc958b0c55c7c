"""Hertz contact theory for an elastic sphere (or disc) hitting a plane.

Pure array functions, SI units. These are the oracles that the DEM
verification compares LAMMPS against (Johnson, *Contact Mechanics*, 1985,
section 11.4; Thornton, *Granular Dynamics, Contact Mechanics and Particle
System Simulations*, 2015).
"""

from __future__ import annotations

import numpy as np

#: t_c = HERTZ_DURATION_FACTOR * delta_max / v for an elastic Hertz impact:
#: 2 * integral_0^1 dx / sqrt(1 - x^(5/2)) (Johnson 1985, eq. 11.24).
HERTZ_DURATION_FACTOR = 2.943275


def youngs_modulus(shear_modulus, poisson_ratio):
    """Young's modulus E = 2 G (1 + nu) [Pa].

    Examples
    --------
    >>> youngs_modulus(40e9, 0.25)
    100000000000.0
    """
    return 2.0 * np.asarray(shear_modulus, dtype=float) * (1.0 + np.asarray(poisson_ratio, dtype=float))


def effective_modulus(youngs_1, poisson_1, youngs_2=None, poisson_2=None):
    """Effective modulus E* = 1 / ((1 - nu1^2)/E1 + (1 - nu2^2)/E2) [Pa].

    With one material given, both bodies are of that material, as LAMMPS'
    ``hertz/material`` assumes for a particle against a granular wall.

    Examples
    --------
    >>> round(float(effective_modulus(100e9, 0.25)) / 1e9, 3)
    53.333
    """
    youngs_2 = youngs_1 if youngs_2 is None else youngs_2
    poisson_2 = poisson_1 if poisson_2 is None else poisson_2
    return 1.0 / ((1.0 - np.square(poisson_1)) / youngs_1 + (1.0 - np.square(poisson_2)) / youngs_2)


def effective_radius(radius_1, radius_2=np.inf):
    """Effective radius R* = R1 R2 / (R1 + R2) [m]; a plane has R2 = inf."""
    radius_1 = np.asarray(radius_1, dtype=float)
    radius_2 = np.asarray(radius_2, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.isinf(radius_2), radius_1, radius_1 * radius_2 / (radius_1 + radius_2))


def hertz_force(overlap, effective_modulus, effective_radius):
    """Normal Hertz force F = 4/3 E* sqrt(R*) delta^(3/2) [N]."""
    overlap = np.clip(np.asarray(overlap, dtype=float), 0.0, None)
    return 4.0 / 3.0 * effective_modulus * np.sqrt(effective_radius) * overlap ** 1.5


def hertz_max_overlap(mass, speed, effective_modulus, effective_radius):
    """Maximum overlap of an elastic Hertz impact [m].

    delta_max = (15 m v^2 / (16 E* sqrt(R*)))^(2/5), with ``mass`` the
    effective mass [kg] (the body's own mass against a fixed plane) and
    ``speed`` the normal approach speed [m/s].
    """
    return (15.0 * mass * np.square(speed) / (16.0 * effective_modulus * np.sqrt(effective_radius))) ** 0.4


def hertz_peak_force(mass, speed, effective_modulus, effective_radius):
    """Peak force of an elastic Hertz impact, F(delta_max) [N]."""
    delta = hertz_max_overlap(mass, speed, effective_modulus, effective_radius)
    return hertz_force(delta, effective_modulus, effective_radius)


def hertz_contact_duration(mass, speed, effective_modulus, effective_radius):
    """Duration of an elastic Hertz impact, 2.9432 delta_max / v [s].

    Examples
    --------
    >>> t = hertz_contact_duration(749.5, 5.0, 53.33e9, 0.3)
    >>> 1.5e-3 < t < 2.5e-3
    True
    """
    delta = hertz_max_overlap(mass, speed, effective_modulus, effective_radius)
    return HERTZ_DURATION_FACTOR * delta / np.asarray(speed, dtype=float)


def rayleigh_time(radius, density, shear_modulus, poisson_ratio):
    """Rayleigh wave transit time of a grain, pi R sqrt(rho/G) / (0.1631 nu + 0.8766) [s].

    The usual bound on the DEM time step (a fraction 0.1-0.3 of it) for
    Hertzian contacts.

    Examples
    --------
    >>> round(float(rayleigh_time(0.1442, 2650.0, 40e9, 0.25)) * 1e6, 1)
    127.1
    """
    return (np.pi * np.asarray(radius, dtype=float) * np.sqrt(density / np.asarray(shear_modulus, dtype=float))
            / (0.1631 * poisson_ratio + 0.8766))


def disc_mass(radius, density, thickness=1.0):
    """Mass of a disc of unit thickness, rho pi R^2 t [kg]."""
    return density * np.pi * np.square(radius) * thickness


def disc_inertia_factor():
    """I / (m R^2) of a disc (1/2); a sphere has 2/5."""
    return 0.5
