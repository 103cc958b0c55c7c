"""Find the engine in a fixed, documented order; never guess further."""

from __future__ import annotations

import os
import shutil

from ..errors import EngineNotFoundError
from .base import Engine

#: Environment variable naming the engine: ``python`` or a path to ``lmp``.
ENV_VAR = "ROCKPIPE_LMP"

_HOW_TO_FIX = (
    'Install the in-process engine with  pip install "lammps[mpi]==2025.7.22.4.0"  '
    f"(the README's commands do it), or point {ENV_VAR} / --engine at an lmp executable "
    "built with the GRANULAR and RIGID packages.")


def _from_spec(spec: str) -> Engine:
    if spec == "python":
        from .inprocess import InProcessEngine
        return InProcessEngine()
    from .external import ExternalEngine
    return ExternalEngine(spec)


def find_engine(engine: str | Engine | None = None) -> Engine:
    """Return the engine to use.

    Parameters
    ----------
    engine : str or Engine, optional
        ``"python"`` for the in-process binding, a path or name of an ``lmp``
        executable, or an :class:`Engine` instance (returned as is).

    Raises
    ------
    EngineNotFoundError
        When nothing in the order below works; the message says how to fix it.

    Notes
    -----
    Order: the argument, then ``$ROCKPIPE_LMP``, then the in-process binding
    of the ``lammps`` wheel, then ``lmp`` on the ``PATH``.
    """
    if isinstance(engine, Engine):
        return engine
    if engine:
        return _from_spec(str(engine))
    if os.environ.get(ENV_VAR):
        return _from_spec(os.environ[ENV_VAR])
    try:
        return _from_spec("python")
    except EngineNotFoundError as first:
        on_path = shutil.which("lmp")
        if on_path:
            return _from_spec(on_path)
        raise EngineNotFoundError(f"no LAMMPS engine found ({first}). {_HOW_TO_FIX}") from None
