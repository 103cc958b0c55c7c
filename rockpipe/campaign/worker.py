"""A fast impact runner: one LAMMPS instance kept alive across many impacts.

:func:`rockpipe.dem.impact.run_impact` starts a LAMMPS instance, reads the
bed, runs one impact and throws everything away. A campaign runs 15,000
impacts on the same bed, so :class:`ImpactWorker` does the per-sample work
once and only the impact itself per impact:

* set-up (once): ``lmp_inputs/campaign_setup.lmp.template`` reads the
  settled bed with the settings of ``impact.lmp.template``; the per-atom
  state as read (ids, types, x, v, omega, radius, mass, molecule, image
  flags) is copied into numpy arrays, in LAMMPS' own memory order;
* per impact: the bed is rebuilt from that copy (all atoms are deleted and
  created again in the same order with the exact same doubles, so the
  memory order, hence the neighbour lists and the order of every force
  sum, is that of a fresh instance; contact histories start empty because
  the pair style and wall fixes are new), then
  ``campaign_impact.lmp.template`` (the commands of ``impact.lmp.template``
  after ``read_data``, in the same order) creates the boulder, runs to the
  same halt condition and dumps the boulder exactly as the one-off deck;
  the dump is parsed with :func:`rockpipe.parsing.read_dump` and analysed
  with :func:`rockpipe.dem.impact.analyse_trajectory`;
  ``campaign_reset.lmp.template`` then removes the impact's fixes, computes,
  groups and atoms.

The reflected velocities are therefore the same as ``run_impact``'s, bit
for bit (checked in ``tests/test_campaign.py``).

Clump samples (``fix rigid/small``) are not rebuilt in memory: a rigid fix
keeps its bodies' state and cannot be re-created on new atoms safely in the
2025 wheel (``set`` after ``rigid/small`` crashes). For them the worker
falls back to :func:`run_impact`, one fresh instance per impact, in a
scratch folder; results are identical, only slower.
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .. import __version__
from ..dem.impact import (DUMP_FILE, ImpactResult, analyse_trajectory, impact_values, run_impact)
from ..dem.sample import Sample
from ..dem.settings import ImpactSettings
from ..engine.inprocess import new_instance
from ..errors import EngineError, InputError
from ..parsing import read_dump
from ..rundir import RunFolder
from ..templates import deck_hash, render

log = logging.getLogger(__name__)

SETUP_TEMPLATE = "campaign_setup.lmp"
IMPACT_TEMPLATE = "campaign_impact.lmp"
RESET_TEMPLATE = "campaign_reset.lmp"


def _commands(lmp, deck: str) -> None:
    """Run a rendered deck (several lines) in a live instance."""
    lmp.commands_string(deck)


class ImpactWorker:
    """Runs impacts on one sample in one persistent LAMMPS instance.

    Parameters
    ----------
    sample : Sample or path
        The soil sample.
    scratch : path, optional
        Folder for the instance's log and the boulder's dump (a temporary
        folder, removed by :meth:`close`, when omitted).
    persistent : bool, optional
        Force the fallback (``False``) to one fresh instance per impact.
        Defaults to ``True`` for disc samples, ``False`` for clumps.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, sample: Sample | str | Path, scratch: str | Path | None = None, *,
                 persistent: bool | None = None):
        self.sample = sample if isinstance(sample, Sample) else Sample.load(sample)
        self._own_scratch = scratch is None
        self.scratch = RunFolder.create(tempfile.mkdtemp(prefix="rockpipe-worker-") if scratch is None
                                        else scratch)
        is_disc = self.sample.settings.grain_shape == "disc"
        if persistent is None:
            persistent = is_disc
        if persistent and not is_disc:
            raise InputError("persistent", persistent, "False for clump samples (rigid bodies are not "
                             "rebuilt in memory; they run one fresh instance per impact)")
        self.persistent = persistent
        self._bed_table = self.sample.bed()
        self._lmp = None
        self._state: dict | None = None
        self._setup_key = None
        self.n_impacts = 0
        self.n_restarts = 0

    # -- life cycle -----------------------------------------------------
    def __enter__(self) -> "ImpactWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._drop_instance()
        if self._own_scratch:
            shutil.rmtree(self.scratch.path, ignore_errors=True)

    def _drop_instance(self) -> None:
        if self._lmp is not None:
            try:
                self._lmp.close()
            except Exception:  # pragma: no cover - closing a broken instance
                pass
        self._lmp, self._state, self._setup_key = None, None, None

    @property
    def version(self) -> str:
        lmp = self._ensure_instance(None)
        return f"LAMMPS {lmp.version()}"

    def _ensure_instance(self, values: dict | None):
        key = None if values is None else (values["timestep"], values["skin"])
        if self._lmp is not None and (key is None or key == self._setup_key):
            return self._lmp
        self._drop_instance()
        if values is None:  # only asked for the version: any set-up does
            probe = ImpactSettings()
            values, _ = impact_values(self.sample, probe, self.scratch, bed=self._bed_table)
            key = (values["timestep"], values["skin"])
        lmp = new_instance(self.scratch.log)
        try:
            _commands(lmp, render(SETUP_TEMPLATE, {"bed_data": values["bed_data"],
                                                   "timestep": values["timestep"],
                                                   "skin": values["skin"]}))
            self._state = self._save_state(lmp)
            lmp.command("delete_atoms group all compress no")  # rebuilt before every impact
        except Exception:
            lmp.close()
            raise
        self._lmp, self._setup_key = lmp, key
        return lmp

    # -- the bed in memory -------------------------------------------------
    @staticmethod
    def _save_state(lmp) -> dict:
        n = lmp.extract_global("nlocal")
        ex = lmp.numpy.extract_atom
        return {
            "n": n,
            "id": np.array(ex("id")[:n], dtype=np.int64),
            "type": np.array(ex("type")[:n], dtype=np.int32),
            "x": np.array(ex("x")[:n], dtype=np.float64),
            "v": np.array(ex("v")[:n], dtype=np.float64),
            "omega": np.array(ex("omega")[:n], dtype=np.float64),
            "radius": np.array(ex("radius")[:n], dtype=np.float64),
            "rmass": np.array(ex("rmass")[:n], dtype=np.float64),
            "molecule": np.array(ex("molecule")[:n], dtype=np.int64),
            "image": np.array(ex("image")[:n], dtype=np.int64),
        }

    def _restore_bed(self, lmp) -> None:
        s = self._state
        n = s["n"]
        created = lmp.create_atoms(n, s["id"].tolist(), s["type"].tolist(), s["x"].ravel().tolist(),
                                   s["v"].ravel().tolist(), s["image"].tolist())
        if created != n or lmp.extract_global("nlocal") != n:
            raise EngineError(f"rebuilding the bed created {created} of {n} atoms")
        ex = lmp.numpy.extract_atom
        if not np.array_equal(ex("id")[:n], s["id"]):  # pragma: no cover - order is kept
            raise EngineError("rebuilding the bed changed the atom order")
        ex("omega")[:n] = s["omega"]
        ex("radius")[:n] = s["radius"]
        ex("rmass")[:n] = s["rmass"]
        ex("molecule")[:n] = s["molecule"]

    # -- impacts ----------------------------------------------------------
    def run(self, settings: ImpactSettings) -> ImpactResult:
        """Run one impact; same result as ``run_impact(sample, settings, ...)``.

        Raises :class:`EngineError` when LAMMPS fails (the instance is then
        discarded and rebuilt for the next impact).
        """
        self.n_impacts += 1
        if not self.persistent:
            folder = self.scratch.path / "impact"
            shutil.rmtree(folder, ignore_errors=True)
            return run_impact(self.sample, settings, folder, engine="python")
        values, x = impact_values(self.sample, settings, self.scratch, bed=self._bed_table)
        dump = self.scratch.file(DUMP_FILE)
        dump.unlink(missing_ok=True)
        lmp = self._ensure_instance(values)
        impact_values_ = {k: v for k, v in values.items()
                          if k not in ("bed_data", "timestep", "skin", "soil_integrator")}
        deck = render(IMPACT_TEMPLATE, impact_values_)
        try:
            lmp.command(f"log {self.scratch.log}")  # the log keeps the last impact only
            self._restore_bed(lmp)
            _commands(lmp, deck)
            steps = int(lmp.extract_global("ntimestep"))
            halted = float(lmp.extract_variable("halted")) > 0.5
            _commands(lmp, render(RESET_TEMPLATE, {}))
        except EngineError:
            self._drop_instance()
            self.n_restarts += 1
            raise
        except Exception as exc:  # the binding raises a bare Exception
            self._drop_instance()
            self.n_restarts += 1
            message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise EngineError(f"LAMMPS failed: {message}", command="persistent ImpactWorker",
                              folder=self.scratch.path) from None
        track = read_dump(dump)
        radius = settings.radius_ratio * self.sample.settings.mean_radius
        analysis = analyse_trajectory(track, radius, values["timestep"], halted=halted, dump=dump)
        vx, vy = settings.incident_velocity
        metadata = {"engine": "lammps-python-persistent", "rockpipe_version": __version__,
                    "deck_sha256": deck_hash(deck), "sample": str(self.sample.folder),
                    "sample_porosity": self.sample.porosity, "settings": settings.to_dict()}
        return ImpactResult(x=x, radius=radius, speed=settings.speed, angle_deg=settings.angle_deg,
                            spin=settings.spin, v_in=(vx, vy, radius * settings.spin),
                            timestep=values["timestep"], steps=steps, metadata=metadata, **analysis)


__all__ = ["ImpactWorker"]
