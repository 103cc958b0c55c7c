"""The folder of one engine run: deck, log and dumps, kept for re-parsing."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path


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
        """Write ``payload`` atomically (temporary file, then rename)."""
        target = self.path / name
        tmp = target.with_suffix(target.suffix + ".tmp")
        tmp.write_text(json.dumps(payload, indent=2, sort_keys=True))
        os.replace(tmp, target)
        return target
