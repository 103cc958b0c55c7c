"""LIGGGHTS 3.8 as an external ``liggghts`` executable (the second DEM engine).

LIGGGHTS is a LAMMPS fork with its own granular dialect and no Python
package, so it only ever runs as a subprocess, like
:class:`rockpipe.engine.external.ExternalEngine`. The executable is found
in the fixed order of :func:`rockpipe.engine.locate.search_order` (see :func:`find_liggghts`):

1. the ``executable`` argument (a path or a name on the ``PATH``),
2. the ``ROCKPIPE_LIGGGHTS`` environment variable,
3. ``liggghts`` on the ``PATH`` (Debian's ``liggghts`` package,
   ``./run.sh install-liggghts``).

Decks for it are rendered from the ``lmp_inputs/liggghts_*.lmp.template``
files (see :mod:`rockpipe.dem.liggghts_impact`); a LAMMPS deck does not run
in LIGGGHTS and vice versa.
"""

from __future__ import annotations

import functools
import os
import re
import subprocess

from ..errors import EngineNotFoundError
from ..rundir import RunFolder
from .base import Engine
from .external import run_executable
from .locate import on_path, resolve_executable, search_order

#: Environment variable naming the LIGGGHTS executable (a path or a name).
LIGGGHTS_ENV_VAR = "ROCKPIPE_LIGGGHTS"
#: Name of the executable looked up on the PATH.
LIGGGHTS_EXE = "liggghts"

_HOW_TO_FIX = (
    "Install it with  ./run.sh install-liggghts  (Debian's package: "
    "apt-get install -y --no-install-recommends liggghts), or point "
    f"{LIGGGHTS_ENV_VAR} at a liggghts executable.")

_VERSION_RE = re.compile(r"LIGGGHTS \(Version ([^,)]+)")


class LiggghtsEngine(Engine):
    """Run LIGGGHTS decks with a ``liggghts`` executable in a subprocess."""

    name = "liggghts-exe"

    def __init__(self, executable: str | os.PathLike):
        self.executable = resolve_executable(executable, program="LIGGGHTS", how_to_fix=_HOW_TO_FIX)

    @functools.cached_property
    def version(self) -> str:
        """E.g. ``"LIGGGHTS-PUBLIC 3.8.0"`` (from the banner of ``liggghts -h``)."""
        try:
            out = subprocess.run([str(self.executable), "-log", "none", "-h"], capture_output=True, text=True,
                                 timeout=60, stdin=subprocess.DEVNULL).stdout
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise EngineNotFoundError(f"cannot run {self.executable}: {exc}") from exc
        return parse_version(out)

    def _execute(self, run: RunFolder) -> str:
        return run_executable(self.executable, run, "LIGGGHTS")


def parse_version(banner: str) -> str:
    """The version in a LIGGGHTS banner.

    Examples
    --------
    >>> parse_version("LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0, compiled 2022-01-26)")
    'LIGGGHTS-PUBLIC 3.8.0'
    >>> parse_version("something else")
    'LIGGGHTS (unknown version)'
    """
    match = _VERSION_RE.search(banner)
    return match.group(1).strip() if match else "LIGGGHTS (unknown version)"


def find_liggghts(executable: str | os.PathLike | LiggghtsEngine | None = None) -> LiggghtsEngine:
    """Return the LIGGGHTS engine to use.

    Parameters
    ----------
    executable : str, path or LiggghtsEngine, optional
        A path or name of a ``liggghts`` executable, or an engine (returned
        as is).

    Raises
    ------
    EngineNotFoundError
        No executable in any of the places below; the message lists them and
        says how to install LIGGGHTS.

    Notes
    -----
    Order (:func:`~rockpipe.engine.locate.search_order`, the one of
    :func:`~rockpipe.engine.find_engine`): the argument, then
    ``$ROCKPIPE_LIGGGHTS``, then ``liggghts`` on the ``PATH``. Nothing else
    is guessed.
    """
    if isinstance(executable, LiggghtsEngine):
        return executable
    return search_order(executable, env_var=LIGGGHTS_ENV_VAR, make=LiggghtsEngine,
                        fallbacks=((f"{LIGGGHTS_EXE} on the PATH", on_path(LIGGGHTS_EXE, LiggghtsEngine)),),
                        program="LIGGGHTS", how_to_fix=_HOW_TO_FIX)
