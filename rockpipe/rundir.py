"""The folder of one engine run: deck, log and dumps, kept for re-parsing."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path


def write_json_atomic(target: Path, payload: dict, default=None) -> Path:
    """Write ``payload`` as JSON so that readers never see a partial file.

    The text goes to a temporary file beside ``target`` (named with the
    process id, so concurrent writers do not collide) and is renamed over
    it; a kill at any moment leaves either the old file or the new one.
    """
    target = Path(target)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True, default=default))
    os.replace(tmp, target)
    return target


@dataclass(frozen=True)
class RunFolder:
    """Owns every file of one LAMMPS run.

    Attributes
    ----------
    path : Path
        The run's own folder; created on construction via :meth:`create`.
    """

    path: Path

    @classmethod
    def create(cls, path: str | os.PathLike) -> "RunFolder":
        folder = Path(path).resolve()
        folder.mkdir(parents=True, exist_ok=True)
        return cls(folder)

    @property
    def deck(self) -> Path:
        return self.path / "in.lmp"

    @property
    def log(self) -> Path:
        return self.path / "log.lammps"

    def file(self, name: str) -> Path:
        """Path of an output file of this run (dump, data file...)."""
        return self.path / name

    def write_deck(self, text: str) -> Path:
        self.deck.write_text(text)
        return self.deck

    def write_json(self, name: str, payload: dict) -> Path:
        """Write ``payload`` atomically (see :func:`write_json_atomic`)."""
        return write_json_atomic(self.path / name, payload)


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(chunk), b""):
            h.update(block)
    return h.hexdigest()
