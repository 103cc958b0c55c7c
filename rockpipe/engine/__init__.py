"""The DEM engine: LAMMPS in-process (default) or an external executable.

The engine is found in a fixed order (see :func:`find_engine`):

1. the ``engine`` argument (``"python"`` or a path to an ``lmp`` executable),
2. the ``ROCKPIPE_LMP`` environment variable (same values),
3. the in-process Python binding of the PyPI wheel ``lammps[mpi]``,
4. an ``lmp`` executable on the ``PATH`` (e.g. Debian's ``lammps`` package).
"""

from .base import Engine, run_and_check
from .locate import ENV_VAR, find_engine

__all__ = ["Engine", "ENV_VAR", "find_engine", "run_and_check"]
