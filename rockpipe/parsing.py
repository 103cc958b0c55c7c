"""Readers for LAMMPS output: ``dump custom`` files, logs and result lines.

Everything here is a pure function (text, path or open file in, pandas or
plain Python out) so that it can be tested without running LAMMPS.  The
format knowledge is for LAMMPS 22 Jul 2025; the parts used (dump custom
layout, thermo blocks, ``ERROR``/``WARNING`` prefixes) have been stable for
many years.

A ``source`` argument is one of

* a path (``str`` or :class:`os.PathLike`); a ``.gz`` suffix is read with
  :mod:`gzip`, as written by ``dump custom/gz``;
* the text itself, as a ``str`` containing a newline (a one-line string is
  taken as a path, wrap one-line text in :class:`io.StringIO`);
* an open text file, which is read but not closed.
"""

from __future__ import annotations

import gzip
import io
import logging
import os
import re
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Iterator, Union

import numpy as np
import pandas as pd

from rockpipe.errors import EngineError, ParseError

logger = logging.getLogger(__name__)

Source = Union[str, "os.PathLike[str]", IO[str]]

#: Line printed by every deck as its last command; its absence in a log
#: means LAMMPS stopped early (crash, kill, time limit) even without ERROR.
END_MARKER = "ROCKPIPE_END_OF_RUN"

# Per-atom dump columns that LAMMPS writes as integers.  Chosen by name, not
# by looking at the values, so a column's dtype never depends on the data.
_INT_DUMP_COLUMNS = frozenset({"id", "type", "mol", "proc", "procp1", "ix", "iy", "iz"})
_INT_DUMP_PREFIX = re.compile(r"^i2?_")  # fix property/atom i_name, i2_name[k]
# Thermo keywords that are integer counters; every other keyword is float64.
_INT_THERMO_COLUMNS = frozenset({"step", "elapsed", "elaplong", "atoms", "part"})
_TAIL_LINES = 20
_VERSION_RE = re.compile(r"^LAMMPS \((.+)\)\s*$")


@dataclass(frozen=True, eq=False)  # eq=False: comparing DataFrames has no single truth value
class DumpFrame:
    """One snapshot of a ``dump custom`` file.

    Attributes
    ----------
    timestep : int
        Value of the ``ITEM: TIMESTEP`` line.
    natoms : int
        Number of atoms in this frame (may be 0 when the dump group is empty).
    box : tuple of (float, float)
        ``(lo, hi)`` per dimension.  For a triclinic box these are LAMMPS's
        bounding-box values; the tilt factors (third number) are dropped.
    atoms : pandas.DataFrame
        One row per atom, columns named and ordered as in the ``ITEM: ATOMS``
        header.
    """

    timestep: int
    natoms: int
    box: tuple[tuple[float, float], ...]
    atoms: pd.DataFrame


@dataclass
class LogReport:
    """What :func:`scan_log` found in a LAMMPS log.

    Attributes
    ----------
    errors, warnings : list of str
        Lines starting with ``ERROR`` (including ``ERROR on proc N``) and
        ``WARNING``, in order of appearance.
    lost_atoms : bool
        Whether LAMMPS reported ``Lost atoms`` as an error or a warning.
    finished : bool
        Whether a line equal to :data:`END_MARKER` was printed.
    version : str or None
        LAMMPS version from the banner, e.g. ``"22 Jul 2025 - Update 4"``.
    last_lines : str
        The last 20 lines of the log, for error messages.
    """

    errors: list[str]
    warnings: list[str]
    lost_atoms: bool
    finished: bool
    version: str | None
    last_lines: str


class _Truncated(Exception):
    """Internal: the input ended inside a frame (a run killed mid-write)."""

    def __init__(self, lineno: int):
        super().__init__(lineno)
        self.lineno = lineno


def _source_name(source: Source) -> str:
    if hasattr(source, "read"):
        return str(getattr(source, "name", "<stream>"))
    if isinstance(source, str) and ("\n" in source or not source):
        return "<text>"
    return str(Path(source))


@contextmanager
def _open_text(source: Source) -> Iterator[IO[str]]:
    if hasattr(source, "read"):
        yield source  # caller's file: not ours to close
    elif isinstance(source, str) and ("\n" in source or not source):
        yield io.StringIO(source)
    else:
        path = Path(source)
        opener = gzip.open if path.suffix == ".gz" else open
        # errors="replace": a stray byte in a log must not hide the rest of it
        with opener(path, "rt", encoding="utf-8", errors="replace") as handle:
            yield handle


class _Lines:
    """Line reader that counts lines (for error messages) and can peek at EOF."""

    def __init__(self, handle: IO[str], name: str):
        self._it = iter(handle)
        self._pending: str | None = None
        self.name = name
        self.lineno = 0

    def next(self) -> str | None:
        if self._pending is not None:
            line, self._pending = self._pending, None
        else:
            line = next(self._it, None)
        if line is not None:
            self.lineno += 1
        return line

    def at_end(self) -> bool:
        if self._pending is None:
            self._pending = next(self._it, None)
        return self._pending is None

    def value(self) -> str:
        """The line after an ``ITEM:`` header; EOF there means truncation."""
        line = self.next()
        if line is None:
            raise _Truncated(self.lineno)
        return line

    def bad(self, message: str, lineno: int | None = None) -> None:
        """Report a malformed line; on the file's last line it is a truncation."""
        lineno = self.lineno if lineno is None else lineno
        if lineno == self.lineno and self.at_end():
            raise _Truncated(lineno)
        raise ParseError(f"dump {self.name} line {lineno}: {message}")


def _column_array(values: np.ndarray, name: str, lines: _Lines, first_lineno: int) -> np.ndarray:
    """Convert one column of string tokens to int64 or float64 by its name."""
    integer = name in _INT_DUMP_COLUMNS or bool(_INT_DUMP_PREFIX.match(name))
    try:
        return values.astype(np.int64 if integer else np.float64)
    except ValueError:
        pass
    floats = np.empty(len(values))
    for i, token in enumerate(values):  # slow path, only to name the bad line
        try:
            floats[i] = float(token)
        except ValueError:
            lines.bad(f"column {name!r}: {token!r} is not a number", first_lineno + i)
    if integer and np.all(np.isfinite(floats) & (floats == np.round(floats))):
        return floats.astype(np.int64)  # integers written as "3.0" by a custom format
    lines.bad(f"column {name!r} holds non-integer values", first_lineno + len(values) - 1)
    raise AssertionError("unreachable")  # pragma: no cover


def _read_atoms(lines: _Lines, columns: list[str], natoms: int) -> dict[str, np.ndarray]:
    first_lineno = lines.lineno + 1
    rows = []
    for _ in range(natoms):
        line = lines.next()
        if line is None:
            raise _Truncated(lines.lineno)
        tokens = line.split()
        if len(tokens) != len(columns):
            lines.bad(f"expected {len(columns)} values ({' '.join(columns)}), got {len(tokens)}")
        rows.append(tokens)
    table = np.array(rows, dtype=str).reshape(natoms, len(columns))
    return {name: _column_array(table[:, j], name, lines, first_lineno) for j, name in enumerate(columns)}


def _read_number(lines: _Lines, kind: type, what: str):
    text = lines.value().strip()
    try:
        return kind(text)
    except ValueError:
        lines.bad(f"{what} {text!r} is not a number")


def _read_frame(lines: _Lines) -> tuple | None:
    """Read one frame as (timestep, natoms, box, {column: array}); None at a clean end.

    Frames stay plain arrays here: building a DataFrame per frame costs
    more than the parsing itself for the one-atom dumps of an impact.
    """
    timestep = natoms = box = None
    while True:
        line = lines.next()
        if line is None:
            if timestep is None and natoms is None and box is None:
                return None
            raise _Truncated(lines.lineno)
        text = line.strip()
        if not text:
            continue
        if not text.startswith("ITEM:"):
            lines.bad(f"expected an 'ITEM:' line, got {text[:60]!r}")
        item = text[len("ITEM:"):].strip()
        if item == "TIMESTEP":
            timestep = _read_number(lines, int, "timestep")
        elif item == "NUMBER OF ATOMS":
            natoms = _read_number(lines, int, "number of atoms")
        elif item.startswith("BOX BOUNDS"):
            bounds = []
            for _ in range(3):  # LAMMPS writes three lines even for 2d runs
                parts = lines.value().split()
                try:
                    bounds.append((float(parts[0]), float(parts[1])))
                except (ValueError, IndexError):
                    lines.bad(f"bad box bounds line {' '.join(parts)!r}")
            box = tuple(bounds)
        elif item.startswith("ATOMS"):
            if timestep is None or natoms is None or box is None:
                raise ParseError(f"dump {lines.name} line {lines.lineno}: ITEM: ATOMS before "
                                 "TIMESTEP, NUMBER OF ATOMS and BOX BOUNDS")
            return timestep, natoms, box, _read_atoms(lines, item.split()[1:], natoms)
        elif item in ("UNITS", "TIME"):  # dump_modify units/time yes: one value line
            lines.value()
        else:
            raise ParseError(f"dump {lines.name} line {lines.lineno}: unknown item {text!r}")


def _iter_raw_frames(source: Source, allow_truncated: bool) -> Iterator[tuple]:
    """Frames as :func:`_read_frame` tuples, handling truncation."""
    name = _source_name(source)
    with _open_text(source) as handle:
        lines = _Lines(handle, name)
        while True:
            start = lines.lineno + 1
            try:
                frame = _read_frame(lines)
            except _Truncated as exc:
                if allow_truncated:
                    logger.warning("dump %s: dropping the partial frame starting at line %d",
                                   name, start)
                    return
                raise ParseError(f"dump {name} line {exc.lineno}: file ends inside the frame "
                                 f"starting at line {start} (truncated dump; pass "
                                 "allow_truncated=True to keep the complete frames)") from None
            if frame is None:
                return
            yield frame


def iter_dump_frames(source: Source, allow_truncated: bool = False) -> Iterator[DumpFrame]:
    r"""Iterate over the frames of a LAMMPS ``dump custom`` file.

    The file is streamed, one frame in memory at a time.

    Parameters
    ----------
    source : path, str or file
        The dump (see the module docstring for the accepted forms).
    allow_truncated : bool, default False
        If True, a last frame cut short (a run killed while writing) is
        dropped silently (a warning is logged) and iteration stops after the
        last complete frame.  If False it raises :class:`ParseError`.

    Yields
    ------
    DumpFrame
        Columns come from the ``ITEM: ATOMS`` header.  ``id``, ``type``,
        ``mol``, ``proc``, ``procp1``, ``ix``/``iy``/``iz`` and ``i_*``
        columns are int64, all others float64.

    Raises
    ------
    ParseError
        Malformed content, naming the file and line (always, even with
        ``allow_truncated``), or a truncated last frame.

    Examples
    --------
    >>> text = "\n".join(["ITEM: TIMESTEP", "100", "ITEM: NUMBER OF ATOMS", "2",
    ...                   "ITEM: BOX BOUNDS pp pp pp", "0 1", "0 1", "-0.5 0.5",
    ...                   "ITEM: ATOMS type id x", "1 7 0.5", "2 3 0.25", ""])
    >>> [frame] = iter_dump_frames(text)
    >>> frame.timestep, frame.natoms, frame.box[2]
    (100, 2, (-0.5, 0.5))
    >>> frame.atoms
       type  id     x
    0     1   7  0.50
    1     2   3  0.25
    """
    for timestep, natoms, box, data in _iter_raw_frames(source, allow_truncated):
        yield DumpFrame(timestep=timestep, natoms=natoms, box=box, atoms=pd.DataFrame(data, columns=list(data)))


def read_dump(source: Source, allow_truncated: bool = False) -> pd.DataFrame:
    r"""Read all frames of a ``dump custom`` file into one long table.

    Parameters
    ----------
    source : path, str or file
        The dump (see the module docstring).
    allow_truncated : bool, default False
        Passed to :func:`iter_dump_frames`.

    Returns
    -------
    pandas.DataFrame
        A ``timestep`` column (int64) followed by the dump's columns, one row
        per atom per frame, frames in file order.

    Raises
    ------
    ParseError
        If the dump is empty (no complete frame) or malformed.

    Examples
    --------
    >>> frame = ["ITEM: NUMBER OF ATOMS", "1", "ITEM: BOX BOUNDS pp pp pp",
    ...          "0 1", "0 1", "0 1", "ITEM: ATOMS id x", "1 0.5"]
    >>> text = "\n".join(["ITEM: TIMESTEP", "0"] + frame + ["ITEM: TIMESTEP", "10"] + frame)
    >>> read_dump(text)
       timestep  id    x
    0         0   1  0.5
    1        10   1  0.5
    """
    fast = _read_uniform_dump(source)
    if fast is not None:
        return fast
    frames = list(_iter_raw_frames(source, allow_truncated))
    if not frames:
        raise ParseError(f"dump {_source_name(source)} is empty (no complete frame)")
    pieces = []  # consecutive frames with the same columns are joined as arrays
    for timestep, natoms, _, data in frames:
        stamped = {"timestep": np.full(natoms, timestep, dtype=np.int64), **data}
        if pieces and list(pieces[-1][0]) == list(stamped):
            pieces[-1].append(stamped)
        else:
            pieces.append([stamped])
    tables = [pd.DataFrame({c: np.concatenate([f[c] for f in group]) for c in group[0]})
              for group in pieces]
    # Empty frames add no rows; leaving them out keeps pandas from warning
    # about (and re-typing) empty pieces.  All empty: keep one for the columns.
    non_empty = [t for t in tables if len(t)] or tables[:1]
    return pd.concat(non_empty, ignore_index=True) if len(non_empty) > 1 else non_empty[0]


def _read_uniform_dump(source: Source) -> pd.DataFrame | None:
    """Fast path of :func:`read_dump` for the common case, or None.

    When every frame has the same atom count and columns (an impact's
    boulder track: thousands of one-atom frames), the frames are sliced
    out of the text at fixed strides and converted in one go. Anything
    irregular (truncation, empty frames, extra items) returns None and
    the careful line-by-line reader takes over, with its error messages.
    """
    if not isinstance(source, (str, os.PathLike)) or (isinstance(source, str) and "\n" in source):
        return None
    if str(source).endswith(".gz"):
        return None
    try:
        lines = Path(source).read_text().splitlines()
    except OSError:
        return None
    if len(lines) < 10 or lines[0] != "ITEM: TIMESTEP" or not lines[8].startswith("ITEM: ATOMS"):
        return None
    try:
        natoms = int(lines[3])
    except ValueError:
        return None
    stride = 9 + natoms
    if natoms < 1 or len(lines) % stride:
        return None
    frames = len(lines) // stride
    header = lines[8]
    if any(lines[k * stride] != "ITEM: TIMESTEP" or lines[k * stride + 8] != header
           or lines[k * stride + 3] != lines[3] for k in range(frames)):
        return None
    columns = header.split()[2:]
    rows = [lines[k * stride + 9 + i] for k in range(frames) for i in range(natoms)]
    try:
        table = np.array([r.split() for r in rows], dtype=str)
        steps = np.array([lines[k * stride + 1] for k in range(frames)], dtype=np.int64)
    except ValueError:
        return None
    if table.ndim != 2 or table.shape[1] != len(columns):
        return None
    data = {"timestep": np.repeat(steps, natoms)}
    for j, name in enumerate(columns):
        integer = name in _INT_DUMP_COLUMNS or bool(_INT_DUMP_PREFIX.match(name))
        try:
            data[name] = table[:, j].astype(np.int64 if integer else np.float64)
        except ValueError:
            return None
    return pd.DataFrame(data)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _thermo_table(columns: list[str], rows: list[list[str]]) -> pd.DataFrame:
    table = np.array(rows, dtype=str).reshape(len(rows), len(columns))
    data = {}
    for j, name in enumerate(columns):
        values = table[:, j]
        if name.lower() in _INT_THERMO_COLUMNS:
            try:
                data[name] = values.astype(np.int64)
                continue
            except ValueError:  # e.g. a float format set by thermo_modify
                pass
        data[name] = values.astype(np.float64)
    return pd.DataFrame(data, columns=columns)


def read_thermo(source: Source) -> list[pd.DataFrame]:
    r"""Read the thermo output blocks of a LAMMPS log, one table per run.

    A block starts at the header line beginning with ``Step`` that follows
    a ``Per MPI rank memory allocation`` line and ends at ``Loop time of``.
    Lines inside a block that are not a full row of numbers (``WARNING``
    lines and their ``For more information`` follow-up, for instance) are
    skipped.  A block cut short by an error or a kill is returned with the
    rows printed so far.

    Parameters
    ----------
    source : path, str or file
        The log (see the module docstring).

    Returns
    -------
    list of pandas.DataFrame
        Columns named as in the header; ``Step`` (and ``Elapsed``,
        ``Elaplong``, ``Atoms``, ``Part``) int64, the rest float64.

    Examples
    --------
    >>> log = "\n".join(["Per MPI rank memory allocation (min/avg/max) = 2.7 | 2.7 | 2.7 Mbytes",
    ...                  "   Step          Temp          Press",
    ...                  "         0   3             -3.72",
    ...                  "WARNING: Lost atoms: original 32 current 23",
    ...                  "        10   2.129          2.26",
    ...                  "Loop time of 0.0019 on 1 procs for 10 steps with 23 atoms"])
    >>> [run] = read_thermo(log)
    >>> run
       Step   Temp  Press
    0     0  3.000  -3.72
    1    10  2.129   2.26
    """
    tables: list[pd.DataFrame] = []
    columns: list[str] | None = None
    rows: list[list[str]] = []
    after_memory_line = False
    with _open_text(source) as handle:
        for line in handle:
            tokens = line.split()
            if columns is None:
                if line.lstrip().startswith("Per MPI rank memory allocation"):
                    after_memory_line = True
                elif after_memory_line and tokens[:1] == ["Step"]:
                    columns, rows, after_memory_line = tokens, [], False
                continue
            if line.startswith("Loop time of"):
                tables.append(_thermo_table(columns, rows))
                columns = None
            elif len(tokens) == len(columns) and all(map(_is_number, tokens)):
                rows.append(tokens)
            elif tokens:
                logger.debug("thermo block: skipping line %r", line.rstrip())
    if columns is not None:
        logger.info("log ends inside a thermo block: keeping its %d rows", len(rows))
        tables.append(_thermo_table(columns, rows))
    return tables


def scan_log(text: str) -> LogReport:
    r"""Collect errors, warnings and completion status from a LAMMPS log.

    Parameters
    ----------
    text : str
        The whole log text (read the file first; see :func:`check_log`).

    Returns
    -------
    LogReport

    Examples
    --------
    >>> report = scan_log("\n".join(["LAMMPS (22 Jul 2025 - Update 4)",
    ...                              "WARNING: Lost atoms: original 32 current 23",
    ...                              'print "ROCKPIPE_END_OF_RUN"', "ROCKPIPE_END_OF_RUN"]))
    >>> report.version, report.errors, report.lost_atoms, report.finished
    ('22 Jul 2025 - Update 4', [], True, True)
    """
    lines = text.splitlines()
    errors = [line.rstrip() for line in lines if line.startswith("ERROR")]
    warnings = [line.rstrip() for line in lines if line.startswith("WARNING")]
    version = next((m.group(1) for m in map(_VERSION_RE.match, lines) if m), None)
    return LogReport(
        errors=errors,
        warnings=warnings,
        lost_atoms=any("Lost atoms" in line for line in errors + warnings),
        # Exact match: the echoed command ``print "ROCKPIPE_END_OF_RUN"`` must not count.
        finished=any(line.strip() == END_MARKER for line in lines),
        version=version,
        last_lines="\n".join(lines[-_TAIL_LINES:]),
    )


def check_log(log_path: str | os.PathLike[str], *, command: str | None = None,
              folder: str | os.PathLike[str] | None = None) -> LogReport:
    r"""Scan a LAMMPS log and raise if the run failed.

    Parameters
    ----------
    log_path : path
        The ``log.lammps`` of the run.
    command : str, optional
        The command that ran, copied into the error for diagnosis.
    folder : path, optional
        The run folder, copied into the error.

    Returns
    -------
    LogReport
        For a run that finished cleanly (warnings other than lost atoms are
        allowed).

    Raises
    ------
    EngineError
        If the log is missing, has an ``ERROR`` line (the message is the first
        one), reports lost atoms, or lacks the :data:`END_MARKER` line.  The
        error carries ``command``, ``folder`` and the log's last lines.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> log = pathlib.Path(tempfile.mkdtemp()) / "log.lammps"
    >>> _ = log.write_text("LAMMPS (22 Jul 2025 - Update 4)\nROCKPIPE_END_OF_RUN\n")
    >>> check_log(log).finished
    True
    >>> _ = log.write_text("LAMMPS (22 Jul 2025 - Update 4)\nERROR: Unknown command: foo\n")
    >>> check_log(log, folder=log.parent)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    rockpipe.errors.EngineError: ERROR: Unknown command: foo
    ...
    """
    path = Path(log_path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise EngineError(f"LAMMPS log {path} not found: the engine did not start "
                          "or wrote its log elsewhere", command=command, folder=folder) from None
    report = scan_log(text)
    if report.errors:
        reason = report.errors[0]
    elif report.lost_atoms:
        lost = next(line for line in report.warnings if "Lost atoms" in line)
        reason = f"atoms were lost during the run ({lost}); log {path}"
    elif not report.finished:
        reason = (f"LAMMPS stopped before the end-of-run marker {END_MARKER!r} "
                  f"(killed, out of time, or crashed); log {path}")
    else:
        return report
    raise EngineError(reason, command=command, folder=folder, log_tail=report.last_lines)


def _convert(value: str) -> int | float | str:
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def read_key_values(source: Source, prefix: str = "ROCKPIPE") -> dict[str, int | float | str]:
    r"""Collect the ``PREFIX key value`` result lines a deck printed.

    Parameters
    ----------
    source : path, str or file
        Usually the log (see the module docstring).
    prefix : str, default "ROCKPIPE"
        First word of the result lines.  Echoed ``print "ROCKPIPE ..."``
        commands start with ``print`` and are therefore ignored.

    Returns
    -------
    dict
        ``key -> value``; the value is an int or float when it parses as
        one, else the rest of the line as a string.  A key printed several
        times keeps its last value.

    Examples
    --------
    >>> read_key_values("ROCKPIPE natoms 412\nROCKPIPE porosity 0.2031\n"
    ...                 "ROCKPIPE status converged\nROCKPIPE porosity 0.25\n")
    {'natoms': 412, 'porosity': 0.25, 'status': 'converged'}
    """
    values: dict[str, int | float | str] = {}
    with _open_text(source) as handle:
        for line in handle:
            tokens = line.split()
            if not tokens or tokens[0] != prefix:
                continue
            if len(tokens) < 3:
                logger.warning("result line without a value: %r", line.rstrip())
                continue
            values[tokens[1]] = _convert(" ".join(tokens[2:]))
    return values
