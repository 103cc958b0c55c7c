"""Impact tables simulated from known bouncing-model parameters.

Used by the tests (parameter recovery) and to try the fitting pipeline
without a DEM campaign. The table has the columns of the impact database
(:mod:`rockpipe.campaign.database`) that :mod:`rockpipe.bouncing.data` reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..errors import InputError

#: Names of the 9 entries of vec(A), row-major.
COEFFICIENTS = ("a_xx", "a_xy", "a_xw", "a_yx", "a_yy", "a_yw", "a_wx", "a_wy", "a_ww")

#: Incident conditions of Table 2 of the reference paper.
TABLE2_V = (5.0, 10.0, 15.0, 20.0, 25.0)
TABLE2_ALPHA = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
TABLE2_OMEGA = (-6.0, -3.0, 0.0, 3.0, 6.0)


@dataclass
class TrueParameters:
    """Known parameters of the hierarchical model."""

    M_a: np.ndarray                       # (9,)
    tau_a: np.ndarray                     # (9,) sd's of vec(A)
    Omega_a: np.ndarray                   # (9, 9) correlation of vec(A)
    sigma: np.ndarray                     # (3,) residual sd's
    Omega: np.ndarray = field(default_factory=lambda: np.eye(3))   # residual correlation

    @property
    def Sigma_a(self) -> np.ndarray:
        return self.tau_a[:, None] * self.Omega_a * self.tau_a[None, :]

    @property
    def Sigma(self) -> np.ndarray:
        return self.sigma[:, None] * self.Omega * self.sigma[None, :]


def default_true_parameters() -> TrueParameters:
    """Plausible values (rebound of a sphere on a granular soil, R_b = R_m)."""
    M_a = np.array([0.60, 0.05, -0.10,
                    0.05, -0.45, 0.02,
                    0.25, 0.05, 0.30])
    tau_a = np.array([0.08, 0.05, 0.05, 0.05, 0.08, 0.04, 0.10, 0.05, 0.08])
    Omega_a = np.eye(9)
    Omega_a[0, 8] = Omega_a[8, 0] = 0.5      # a_xx with a_ww
    Omega_a[0, 4] = Omega_a[4, 0] = -0.3     # a_xx with a_yy
    sigma = np.array([0.4, 0.3, 0.5])
    Omega = np.array([[1.0, 0.2, 0.3], [0.2, 1.0, 0.0], [0.3, 0.0, 1.0]])
    return TrueParameters(M_a, tau_a, Omega_a, sigma, Omega)


def incident_velocities(n: int, rng: np.random.Generator, radius: float = 1.0) -> np.ndarray:
    """``n`` incident generalised velocities (v_x, v_y, R_b omega), drawn from Table 2."""
    V = rng.choice(TABLE2_V, n)
    alpha = np.deg2rad(rng.choice(TABLE2_ALPHA, n))
    omega = rng.choice(TABLE2_OMEGA, n)
    # alpha is measured from the vertical here: alpha = 0 is a normal impact.
    return np.column_stack([V * np.sin(alpha), -V * np.cos(alpha), radius * omega])


def grid_velocities(n: int, radius: float = 1.0) -> np.ndarray:
    """The first ``n`` incident velocities of the Table 2 grid, repeated if ``n`` > 150.

    The grid is the campaign's (every speed x angle x spin, spin fastest);
    :func:`simulate_table` with ``design="grid"`` gives it to every point, as
    an impact campaign does.
    """
    V, alpha, omega = (np.array(v, dtype=float).ravel() for v in np.meshgrid(
        TABLE2_V, np.deg2rad(TABLE2_ALPHA), TABLE2_OMEGA, indexing="ij"))
    full = np.column_stack([V * np.sin(alpha), -V * np.cos(alpha), radius * omega])
    return np.tile(full, (-(-n // len(full)), 1))[:n]


def simulate_table(n_points: int = 30, n_impacts: int | np.ndarray = 40, *,
                   truth: TrueParameters | None = None, seed: int = 0,
                   config_id: str = "sim", sample_id: str = "sim",
                   design: str = "random") -> tuple[pd.DataFrame, dict]:
    """Simulate an impact table from the hierarchical model.

    ``design="random"``: each impact's incident condition is drawn from the
    Table 2 values; ``"grid"``: every point gets the same conditions, the
    Table 2 grid in order (:func:`grid_velocities`; 150 impacts = the full
    grid once), as in an impact campaign.

    Returns the table (status "ok" everywhere) and the true values: ``M_a``,
    ``tau_a``, ``Sigma_a``, ``sigma``, ``Sigma`` and ``A`` (points x 3 x 3).
    """
    if design not in ("random", "grid"):
        raise InputError("design", design, "'random' or 'grid'")
    truth = truth or default_true_parameters()
    rng = np.random.default_rng(seed)
    counts = np.broadcast_to(np.asarray(n_impacts, dtype=int), (n_points,))
    a = rng.multivariate_normal(truth.M_a, truth.Sigma_a, size=n_points)
    A = a.reshape(n_points, 3, 3)                      # row-major
    rows = []
    for p in range(n_points):
        x = incident_velocities(int(counts[p]), rng) if design == "random" else grid_velocities(int(counts[p]))
        e = rng.multivariate_normal(np.zeros(3), truth.Sigma, size=len(x))
        y = x @ A[p].T + e
        for xi, yi in zip(x, y):
            rows.append((p, *xi, *yi))
    df = pd.DataFrame(rows, columns=["point", "vx_in", "vy_in", "Rw_in", "vx_re", "vy_re", "Rw_re"])
    df.insert(0, "sample_id", sample_id)
    df.insert(0, "config_id", config_id)
    df["status"] = "ok"
    true = {"M_a": truth.M_a, "tau_a": truth.tau_a, "Sigma_a": truth.Sigma_a,
            "sigma": truth.sigma, "Sigma": truth.Sigma, "A": A}
    return df, true


def simulate_classical_table(n_points: int = 30, n_impacts: int = 30, *, mu_t: float = 0.7,
                             mu_n: float = -0.4, sigma_t: float = 0.08, sigma_n: float = 0.06,
                             s_x: float = 0.3, s_y: float = 0.3, seed: int = 0) -> tuple[pd.DataFrame, dict]:
    """Simulate an impact table from the classical model (eq. 12, random R_t, R_n)."""
    rng = np.random.default_rng(seed)
    R_t = rng.normal(mu_t, sigma_t, n_points)
    R_n = rng.normal(mu_n, sigma_n, n_points)
    rows = []
    for p in range(n_points):
        x = incident_velocities(n_impacts, rng)
        vx = R_t[p] * x[:, 0] + rng.normal(0, s_x, n_impacts)
        vy = R_n[p] * x[:, 1] + rng.normal(0, s_y, n_impacts)
        w = 0.3 * x[:, 2] + rng.normal(0, 0.5, n_impacts)
        for xi, a, b, c in zip(x, vx, vy, w):
            rows.append((p, *xi, a, b, c))
    df = pd.DataFrame(rows, columns=["point", "vx_in", "vy_in", "Rw_in", "vx_re", "vy_re", "Rw_re"])
    df.insert(0, "sample_id", "sim")
    df.insert(0, "config_id", "sim")
    df["status"] = "ok"
    return df, {"mu_t": mu_t, "mu_n": mu_n, "sigma_t": sigma_t, "sigma_n": sigma_n,
                "s_x": s_x, "s_y": s_y, "R_t": R_t, "R_n": R_n}
