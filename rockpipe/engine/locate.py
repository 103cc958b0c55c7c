"""Find the engine in a fixed, documented order; never guess further.

:func:`search_order` is the order itself, shared by every engine: the explicit argument, then an
environment variable, then the engine's own fallbacks in turn (for LAMMPS the in-process binding,
then ``lmp`` on the ``PATH``; for LIGGGHTS ``liggghts`` on the ``PATH``). When nothing is found the
error lists what was tried and says how to fix it. :func:`find_engine` applies it to LAMMPS,
:func:`rockpipe.engine.liggghts.find_liggghts` to LIGGGHTS.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable, Sequence, TypeVar

from ..errors import EngineNotFoundError
from .base import Engine

#: Environment variable naming the engine: ``python`` or a path to ``lmp``.
ENV_VAR = "ROCKPIPE_LMP"
#: Name of the LAMMPS executable looked up on the PATH last.
LMP_EXE = "lmp"

_HOW_TO_FIX = (
    'Install the in-process engine with  pip install "lammps[mpi]==2025.7.22.4.0"  '
    f"(the README's commands do it), or point {ENV_VAR} / --engine at an lmp executable "
    "built with the GRANULAR and RIGID packages.")

E = TypeVar("E")


def resolve_executable(executable: str | os.PathLike, *, program: str, how_to_fix: str) -> Path:
    """Absolute path of ``executable`` (a path, or a name on the ``PATH``).

    Raises
    ------
    EngineNotFoundError
        ``"<program> executable '<name>' not found or not executable"`` followed by ``how_to_fix``.
    """
    resolved = shutil.which(str(executable))
    if resolved is None:
        raise EngineNotFoundError(f"{program} executable {str(executable)!r} not found or not executable. "
                                  f"{how_to_fix}")
    return Path(resolved).resolve()             # runs happen in their own folder: no relative path


def on_path(name: str, make: Callable[[str], E]) -> Callable[[], E]:
    """A fallback of :func:`search_order`: ``make`` applied to ``name`` found on the ``PATH``."""
    def fallback() -> E:
        found = shutil.which(name)
        if found is None:
            raise EngineNotFoundError(f"{name!r} is not on the PATH")
        return make(found)
    return fallback


def search_order(argument, *, env_var: str, make: Callable[[str], E],
                 fallbacks: Sequence[tuple[str, Callable[[], E]]], program: str, how_to_fix: str) -> E:
    """The engine of the first place in the fixed order that names one.

    Parameters
    ----------
    argument : str, path or None
        The caller's choice (``--engine``); used when given.
    env_var : str
        Environment variable used next, when set and not empty.
    make : callable
        Builds the engine from the argument or the variable's value. An explicit choice that does not
        work is an error (it raises), not a reason to look further.
    fallbacks : sequence of (description, factory)
        Tried in turn when neither is given; a factory raising
        :class:`~rockpipe.errors.EngineNotFoundError` passes on to the next.
    program : str
        ``"LAMMPS"``, ``"LIGGGHTS"``: named in the error.
    how_to_fix : str
        Appended to the error when nothing is found.

    Raises
    ------
    EngineNotFoundError
        Nothing in the order works; the message lists each place tried and says how to fix it.
    """
    if argument:
        return make(str(argument))
    if os.environ.get(env_var):
        return make(os.environ[env_var])
    tried = [f"{env_var} is not set"]
    for description, factory in fallbacks:
        try:
            return factory()
        except EngineNotFoundError as exc:
            tried.append(f"{description}: {exc}")
    raise EngineNotFoundError(f"no {program} engine found ({'; '.join(tried)}). {how_to_fix}")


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
    Order (:func:`search_order`): the argument, then ``$ROCKPIPE_LMP``, then
    the in-process binding of the ``lammps`` wheel, then ``lmp`` on the ``PATH``.
    """
    if isinstance(engine, Engine):
        return engine
    return search_order(engine, env_var=ENV_VAR, make=_from_spec,
                        fallbacks=(("in-process binding", lambda: _from_spec("python")),
                                   (f"{LMP_EXE} on the PATH", on_path(LMP_EXE, _from_spec))),
                        program="LAMMPS", how_to_fix=_HOW_TO_FIX)
