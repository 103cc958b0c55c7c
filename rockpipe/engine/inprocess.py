"""LAMMPS through the Python binding of the PyPI wheel ``lammps[mpi]``."""

from __future__ import annotations

import ctypes
import functools
import os
import sys
from pathlib import Path

from ..errors import EngineError, EngineNotFoundError
from ..parsing import scan_log
from ..rundir import RunFolder
from .base import Engine

_INSTALL_HINT = 'install it with: pip install "lammps[mpi]==2025.7.22.4.0"'


@functools.cache
def load_lammps_class():
    """Import and return ``lammps.lammps``, loading MPICH first.

    The wheel's shared library links against ``libmpi.so.12`` shipped in the
    environment's ``lib/`` folder, which the dynamic loader does not search;
    loading it globally first is the one place this is handled.
    """
    libmpi = Path(sys.prefix) / "lib" / "libmpi.so.12"
    if libmpi.is_file():
        try:
            ctypes.CDLL(str(libmpi), mode=ctypes.RTLD_GLOBAL)
        except OSError as exc:
            raise EngineNotFoundError(f"cannot load {libmpi}: {exc}; {_INSTALL_HINT}") from exc
    try:
        from lammps import lammps
    except ImportError as exc:
        raise EngineNotFoundError(f"the LAMMPS Python package is not installed; {_INSTALL_HINT}") from exc
    return lammps


def new_instance(log_path: str | os.PathLike | None = None):
    """A new in-process LAMMPS instance writing its log to ``log_path``."""
    lammps = load_lammps_class()
    args = ["-screen", "none", "-nocite", "-log", str(log_path) if log_path else "none"]
    try:
        return lammps(cmdargs=args)
    except OSError as exc:
        raise EngineNotFoundError(f"the LAMMPS library cannot be loaded ({exc}); {_INSTALL_HINT}") from exc


class InProcessEngine(Engine):
    """Run decks inside this Python process (the fast, default way)."""

    name = "lammps-python"

    def __init__(self):
        probe = new_instance()
        try:
            self._version = f"LAMMPS {probe.version()}"  # e.g. 20250722
            missing = [p for p in ("GRANULAR", "RIGID") if not probe.has_package(p)]
        finally:
            probe.close()
        if missing:
            raise EngineNotFoundError(f"the LAMMPS library lacks the package(s) {missing}; {_INSTALL_HINT}")

    @property
    def version(self) -> str:
        return self._version

    def _execute(self, run: RunFolder) -> str:
        command = f"lammps(cmdargs=['-log', '{run.log}']).file('{run.deck}')"
        lmp = new_instance(run.log)
        try:
            lmp.file(str(run.deck))
        except Exception as exc:  # the binding raises a bare Exception
            message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            tail = scan_log(run.log.read_text()).last_lines if run.log.is_file() else None
            raise EngineError(f"LAMMPS failed: {message}", command=command, folder=run.path,
                              log_tail=tail) from None
        finally:
            lmp.close()
        return command
