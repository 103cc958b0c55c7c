"""Shared helpers of the bouncing-model tests (simulated tables, PyStan builds).

Imported by ``test_bouncing.py``, ``test_bouncing_marginal.py`` and
``test_bouncing_sbc.py``; pytest puts ``tests/`` on ``sys.path`` (rootdir
import mode, no ``__init__.py``), so ``from bouncing_data import ...`` works.
"""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from rockpipe.bouncing import data as D
from rockpipe.bouncing.simulate import simulate_table

#: Fixed prior settings for tests that compare log densities between data
#: sets (the default sigma_prior_sd depends on the data).
FIXED_PRIORS = D.Priors(sigma_prior_sd=0.7)


def simulated(n_points: int, n_impacts, seed: int, *, design: str = "random", priors=None, **kw):
    """A simulated table and what the programs need from it.

    Returns a dict with ``table``, ``true`` (the simulated truth), ``imp``
    (:class:`rockpipe.bouncing.data.Impacts`), and the Stan data of the
    sufficient-statistics programs (``suffstat``), of the marginal program
    (``marginal``, with the design groups) and of the per-impact program
    (``impacts``).
    """
    table, true = simulate_table(n_points, n_impacts, seed=seed, design=design, **kw)
    imp = D.select_impacts(table)
    return {"table": table, "true": true, "imp": imp,
            "suffstat": D.suffstat_data(imp, priors), "marginal": D.marginal_data(imp, priors),
            "impacts": D.impacts_data(imp, priors)}


def require_pystan() -> None:
    """Skip unless PyStan is importable and a C++ compiler is present."""
    try:
        import stan  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"pystan not importable: {exc}")
    cxx = os.environ.get("CXX", "g++")
    if shutil.which(cxx) is None and shutil.which("c++") is None:
        pytest.skip(f"no C++ compiler ({cxx}) on PATH: PyStan cannot build models")


@pytest.fixture(scope="module")
def pystan_ok():
    """Fixture form of :func:`require_pystan` (import it into a test module)."""
    require_pystan()
    return True


def build(name: str, data: dict, seed: int = 1):
    """``stan.build`` of ``stan/<name>.stan`` (cached by httpstan); skip if it cannot compile."""
    from rockpipe.bouncing.backends import BackendError, build_pystan, program_code
    try:
        return build_pystan(program_code(name), data, seed)
    except BackendError as exc:
        if "compil" in str(exc).lower():
            pytest.skip(f"PyStan cannot build {name}: {exc}")
        raise


def in_interval(post, name: str, true, prob: float = 0.9) -> np.ndarray:
    """Whether each true value lies inside its central ``prob`` posterior interval."""
    lo, hi = (1 - prob) / 2, 1 - (1 - prob) / 2
    q = post[name].quantile([lo, hi], dim=("chain", "draw")).values
    return (np.asarray(true) >= q[0]) & (np.asarray(true) <= q[1])
