"""The campaign's results table: one row per impact, written as it goes.

Layout of a campaign folder::

    campaign.json          metadata (engine and version, deck hashes, seeds,
                           rockpipe version, sample porosities, the config)
    parts/part-*.parquet   one file per finished chunk of impacts, each
                           written atomically (temporary file + os.replace)
    samples/seed<N>/       samples generated for the campaign, if any

:func:`load_database` concatenates the parts, drops duplicate impacts (same
:data:`KEY`; the last part written wins) and returns typed columns.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import numpy as np
import pandas as pd

from ..rundir import write_json_atomic

METADATA_FILE = "campaign.json"
PARTS_DIR = "parts"

#: Every column, in order, with its dtype and unit ("-" for none, "" for labels).
SCHEMA: dict[str, tuple[str, str]] = {
    "config_id": ("string", ""), "sample_id": ("string", ""), "point": ("int64", "-"),
    "x": ("float64", "m"), "V": ("float64", "m/s"), "alpha": ("float64", "deg"),
    "omega": ("float64", "rad/s"),
    "vx_in": ("float64", "m/s"), "vy_in": ("float64", "m/s"), "Rw_in": ("float64", "m/s"),
    "vx_re": ("float64", "m/s"), "vy_re": ("float64", "m/s"), "Rw_re": ("float64", "m/s"),
    "contact_duration": ("float64", "s"), "penetration": ("float64", "m"),
    "n_contact_phases": ("int64", "-"), "max_contacts": ("int64", "-"),
    "status": ("string", ""), "reason": ("string", ""),
}
#: Column dtypes, in order.
COLUMNS: dict[str, str] = {name: dtype for name, (dtype, _) in SCHEMA.items()}
#: Column units.
UNITS: dict[str, str] = {name: unit for name, (_, unit) in SCHEMA.items()}

#: One impact of a campaign.
KEY = ["config_id", "point", "V", "alpha", "omega"]

#: Values of ``status``: the impact statuses of rockpipe.dem.impact, plus
#: "error" for an impact the engine failed on (see ``reason``).
STATUSES = ("ok", "stuck", "no_contact", "error")


def empty_table() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=t) for c, t in COLUMNS.items()})


def to_table(rows: list[dict]) -> pd.DataFrame:
    """Rows (dicts with the :data:`COLUMNS`) as a typed table."""
    if not rows:
        return empty_table()
    table = pd.DataFrame(rows)
    missing = [c for c in COLUMNS if c not in table]
    if missing:
        raise ValueError(f"rows lack the column(s) {missing}")
    return table[list(COLUMNS)].astype(COLUMNS)


def parts_folder(folder: str | Path) -> Path:
    return Path(folder) / PARTS_DIR


def write_part(folder: str | Path, rows: list[dict] | pd.DataFrame, name: str | None = None) -> Path:
    """Write one chunk of rows as its own parquet file, atomically."""
    table = rows if isinstance(rows, pd.DataFrame) else to_table(rows)
    parts = parts_folder(folder)
    parts.mkdir(parents=True, exist_ok=True)
    name = name or uuid.uuid4().hex
    target = parts / f"part-{name}.parquet"
    tmp = parts / f".tmp-{name}-{os.getpid()}.parquet"
    table.to_parquet(tmp, index=False)
    os.replace(tmp, target)
    return target


def load_database(folder: str | Path) -> pd.DataFrame:
    """All impacts of a campaign folder, one row per impact key, typed.

    Rows are sorted by the impact key; an impact found in several parts
    (a chunk re-run after an interruption) is kept once.
    """
    parts = sorted(parts_folder(folder).glob("part-*.parquet"), key=lambda p: p.stat().st_mtime_ns)
    if not parts:
        return empty_table()
    tables = [pd.read_parquet(p) for p in parts]
    table = pd.concat([t for t in tables if len(t)] or tables[:1], ignore_index=True)
    table = table[list(COLUMNS)].astype(COLUMNS)
    table = table.drop_duplicates(subset=KEY, keep="last")
    return table.sort_values(KEY, kind="stable").reset_index(drop=True)


def done_keys(folder: str | Path) -> set[tuple]:
    """Impact keys already in the database."""
    table = load_database(folder)
    return set(zip(table["config_id"], table["point"].astype(int), table["V"].astype(float),
                   table["alpha"].astype(float), table["omega"].astype(float)))


def write_metadata(folder: str | Path, payload: dict) -> Path:
    """Write ``campaign.json`` atomically (with the column units)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return write_json_atomic(folder / METADATA_FILE, {**payload, "columns": COLUMNS, "units": UNITS},
                             default=_jsonable)


def read_metadata(folder: str | Path) -> dict:
    return json.loads((Path(folder) / METADATA_FILE).read_text())


def _jsonable(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
