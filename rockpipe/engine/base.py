"""What every engine offers, and the check made after every run."""

from __future__ import annotations

import abc
import logging
from pathlib import Path

from ..errors import EngineError
from ..parsing import LogReport, check_log
from ..rundir import RunFolder

log = logging.getLogger(__name__)


class Engine(abc.ABC):
    """A way to run a LAMMPS deck in a run folder."""

    #: Short name recorded in metadata, e.g. ``"lammps-python"``.
    name: str = "engine"

    @property
    @abc.abstractmethod
    def version(self) -> str:
        """Engine version string, e.g. ``"LAMMPS 22Jul2025"``."""

    @abc.abstractmethod
    def _execute(self, run: RunFolder) -> str:
        """Run ``run.deck`` writing ``run.log``; return the command as text.

        Raise :class:`EngineError` for failures the engine itself reports.
        """

    def describe(self) -> dict:
        """Metadata to store beside results."""
        return {"engine": self.name, "engine_version": self.version}


def run_and_check(engine: Engine, run: RunFolder) -> LogReport:
    """Run the deck of ``run`` with ``engine`` and verify the log.

    A run is accepted only when the log has no ``ERROR`` line, no lost
    atoms and ends with the deck's end-of-run marker.
    """
    log.debug("running %s in %s", run.deck, run.path)
    command = engine._execute(run)
    try:
        return check_log(run.log, command=command, folder=run.path)
    except EngineError:
        raise
    except OSError as exc:  # pragma: no cover - unreadable log
        raise EngineError(f"cannot read the log: {exc}", command=command, folder=run.path) from exc
