"""LAMMPS as an external ``lmp`` executable (bring your own build)."""

from __future__ import annotations

import functools
import re
import signal
import subprocess
from pathlib import Path

from ..errors import EngineError, EngineNotFoundError
from ..parsing import scan_log
from ..rundir import RunFolder
from .base import Engine
from .locate import resolve_executable

_HOW_TO_FIX = "Give the full path of an lmp binary built with the GRANULAR and RIGID packages."


def describe_returncode(code: int) -> str:
    """Turn a process return code into words.

    Examples
    --------
    >>> describe_returncode(-11)
    'terminated by signal 11 (SIGSEGV)'
    >>> describe_returncode(1)
    'exited with code 1'
    """
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = "unknown"
        return f"terminated by signal {-code} ({name})"
    return f"exited with code {code}"


class ExternalEngine(Engine):
    """Run decks with an ``lmp`` executable in a subprocess."""

    name = "lammps-exe"

    def __init__(self, executable: str | Path):
        self.executable = resolve_executable(executable, program="LAMMPS", how_to_fix=_HOW_TO_FIX)

    @functools.cached_property
    def version(self) -> str:
        try:
            out = subprocess.run([str(self.executable), "-h"], capture_output=True, text=True,
                                 timeout=60, stdin=subprocess.DEVNULL).stdout
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise EngineNotFoundError(f"cannot run {self.executable}: {exc}") from exc
        # "Large-scale Atomic/Molecular Massively Parallel Simulator - 22 Jul 2025 - Update 4"
        for line in out.splitlines():
            match = re.search(r"Simulator - (\d{1,2} \w{3} \d{4}.*)$", line.strip())
            if match:
                return f"LAMMPS ({match.group(1)})"
        return "LAMMPS (unknown version)"

    def _execute(self, run: RunFolder) -> str:
        return run_executable(self.executable, run, "LAMMPS")


def run_executable(executable: Path, run: RunFolder, program: str) -> str:
    """Run ``executable`` on the run's deck in its folder; return the command.

    Shared by every engine that is a program (LAMMPS' ``lmp``, LIGGGHTS):
    a non-zero return code becomes an :class:`EngineError` with the log's
    first ``ERROR`` line (or the end of stderr), the command and the folder.
    """
    argv = [str(executable), "-in", str(run.deck), "-log", str(run.log), "-screen", "none", "-nocite"]
    command = " ".join(argv)
    try:
        proc = subprocess.run(argv, cwd=run.path, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    except OSError as exc:
        raise EngineError(f"cannot start {program}: {exc}", command=command, folder=run.path) from exc
    if proc.returncode != 0:
        report = scan_log(run.log.read_text()) if run.log.is_file() else None
        reason = report.errors[0] if report and report.errors else (proc.stderr.strip()[-500:] or "no message")
        raise EngineError(f"{program} {describe_returncode(proc.returncode)}: {reason}",
                          command=command, folder=run.path, log_tail=report.last_lines if report else None)
    return command
