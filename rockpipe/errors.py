"""Exception types of rockpipe.

User errors (bad input, a missing sample, an engine that cannot be found)
derive from :class:`RockpipeError`; the command line prints them without a
traceback and exits with a non-zero code.
"""

from __future__ import annotations

from pathlib import Path


class RockpipeError(Exception):
    """Base class of every error rockpipe raises on purpose."""


class InputError(RockpipeError, ValueError):
    """A parameter is outside its allowed range.

    Parameters
    ----------
    parameter : str
        Name of the offending parameter, as the user spells it.
    value : object
        The value received.
    allowed : str
        Human-readable allowed range, e.g. ``"0.5 <= R_b/R_m <= 5"``.
    """

    def __init__(self, parameter: str, value: object, allowed: str):
        self.parameter = parameter
        self.value = value
        self.allowed = allowed
        super().__init__(f"{parameter} = {value!r} is not allowed: expected {allowed}")


class TemplateError(RockpipeError):
    """A deck template is missing, has an unknown placeholder or lacks a value."""


class EngineNotFoundError(RockpipeError):
    """No usable LAMMPS engine: the message says how to provide one."""


class EngineError(RockpipeError):
    """The engine failed while running a deck.

    Carries the engine's own message, the command that ran, the run folder
    and the last lines of the log so that a failure can be diagnosed
    without rerunning.
    """

    def __init__(self, message: str, *, command: str | None = None,
                 folder: str | Path | None = None, log_tail: str | None = None):
        self.message = message
        self.command = command
        self.folder = None if folder is None else Path(folder)
        self.log_tail = log_tail
        parts = [message]
        if command:
            parts.append(f"command: {command}")
        if folder is not None:
            parts.append(f"run folder: {folder}")
        if log_tail:
            parts.append("last lines of the log:\n" + log_tail)
        super().__init__("\n".join(parts))


class ParseError(RockpipeError):
    """An engine output file (dump, log) is malformed or empty."""


class SampleError(RockpipeError):
    """A soil sample folder is missing, incomplete or corrupt."""
