"""DEM simulation layer of the impact-level mechanisms (issue 6).

The diagnosis compares recordings of single boulder impacts with the DEM
model of the described soil and boulder, and with the same model where one
candidate mechanism is switched on. This module turns an impact-level
set-up (``SETUP.toml``) and a table of incident conditions into simulated
reflected velocities:

* :class:`ImpactSetup` holds the soil, boulder and simulation choices
  (validated, each error naming its TOML key and allowed range) and
  switches a mechanism on with :meth:`ImpactSetup.with_mechanism`;
* :data:`IMPACT_MECHANISMS` is the catalogue: each mechanism is a real DEM
  switch with its parameter, units, baseline and allowed range;
* :func:`simulate_impacts` runs LAMMPS (one impact per condition row, at an
  impact point drawn from the seed) on a bed generated for the set-up, with
  beds and impacts cached on disk and a persistent LAMMPS instance per bed
  and worker process.

Conventions of the recordings (angles from the local surface, velocities in
the incident plane): ``alpha_in`` [deg] in (0, 90] is the angle between the
incident velocity and the surface, so the DEM's angle from the normal is
90 - alpha_in; ``omega_in`` and ``omega_out`` [rad/s] are positive when the
boulder rolls forward, i.e. clockwise for a boulder moving along +x (the
DEM's counter-clockwise spin is -omega); ``vt_out`` [m/s] is positive
forward and ``vn_out`` [m/s] positive away from the soil.

Which mechanisms change what:

* ``contact_damping`` and ``rolling_resistance`` change the impact's
  contact law only: they run on the very bed of the baseline (same seed,
  same impact points), so their shifts are paired, free of bed noise;
* ``soil_depth`` freezes the grains deeper than d below the surface of the
  baseline bed (:func:`rockpipe.dem.sample.with_bedrock`): same surface,
  paired as well;
* ``porosity`` and ``grain_shape`` regenerate the bed (same seed, other
  generation protocol or grains), so their shifts include bed-to-bed noise.
"""

from __future__ import annotations

import atexit
import dataclasses
import hashlib
import json
import logging
import math
import multiprocessing
import os
import shutil
import time
import tomllib
import uuid
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..dem.sample import Sample, generate_sample, with_bedrock
from ..checks import check_range
from ..dem.settings import ContactLaw, ImpactSettings, RollingResistance, SampleSettings
from ..errors import InputError, RockpipeError
from ..templates import template_path

log = logging.getLogger(__name__)


# -- the catalogue --------------------------------------------------------------
@dataclass(frozen=True)
class MechanismSpec:
    """One candidate impact-level mechanism: a DEM switch and its parameter.

    Attributes
    ----------
    name : str
        Catalogue key, e.g. ``"contact_damping"``.
    parameter : str
        Name of its parameter, e.g. ``"restitution"``.
    units : str
        Units of the parameter (``"-"`` when dimensionless).
    baseline : float
        Value meaning "mechanism absent" under the default set-up (use
        :meth:`ImpactSetup.mechanism_spec` for another set-up's).
    allowed : tuple of float
        Closed range the parameter may take (default set-up).
    doc : str
        One sentence: the physics and its expected signature.
    """

    name: str
    parameter: str
    units: str
    baseline: float
    allowed: tuple[float, float]
    doc: str


#: Deposition protocol against the porosity it gives: (2D porosity [-],
#: generation friction [deg], rolling friction during deposition [-]),
#: measured on 60 R_m disc beds, mean of seeds 1 and 2 (seed-to-seed scatter
#: about +-0.01; e.g. 30 deg, no rolling: 0.214 and 0.187). Frictional discs
#: saturate near 0.20 (30 deg and 60 deg both gave 0.201), so looser beds are
#: deposited with rolling resistance (LAMMPS rolling sds) as well; the path
#: raises the friction, then the rolling friction, then the friction again,
#: each column non-decreasing. Friction 0 (the paper's dense soil) is the
#: densest bed this protocol makes.
POROSITY_PROTOCOL = (
    (0.165, 0.0, 0.0),
    (0.201, 30.0, 0.0),
    (0.219, 30.0, 0.1),
    (0.236, 30.0, 0.3),
    (0.247, 30.0, 1.0),
    (0.274, 60.0, 1.0),
)
#: Porosity of frictional deposition without rolling resistance (same beds).
FRICTION_POROSITY = ((0.0, 0.165), (30.0, 0.201), (60.0, 0.201))

#: Resolution of the porosity target and of the clumps' elongation at which
#: beds are generated (and shared between nearby values).
POROSITY_STEP, ELONGATION_STEP = 0.005, 1.0

#: Rolling stiffness and damping of the rolling_resistance mechanism; its
#: parameter is the rolling friction coefficient (LAMMPS ``rolling sds``).
ROLLING_STIFFNESS, ROLLING_DAMPING = 1e9, 1e6  # [N/m], [N s/m]

_DEFAULT_DEPTH = 12.5 * 0.3

IMPACT_MECHANISMS: dict[str, MechanismSpec] = {
    "contact_damping": MechanismSpec(
        "contact_damping", "restitution", "-", 1.0, (0.1, 1.0),
        "Viscous dissipation at every contact (exact normal restitution e of LAMMPS' damping "
        "coeff_restitution, 1 = elastic Hertz-Mindlin): lowers vn_out and e_n, most at normal and "
        "60 deg incidence, vt_out and omega_out little. A boulder heavier than described (outside "
        "the catalogue) can look the same: check the boulder's mass before reading a damping."),
    "rolling_resistance": MechanismSpec(
        "rolling_resistance", "rolling_friction", "-", 0.0, (0.0, 1.0),
        "Rolling friction mu_roll at every contact (LAMMPS rolling sds, k_roll 1e9 N/m, gamma_roll "
        "1e6 N s/m): resists the boulder's rolling on the grains, lowering omega_out most at grazing "
        "incidence while vt_out drops little (the boulder leaves slipping) and vn_out not at all."),
    "porosity": MechanismSpec(
        "porosity", "porosity", "-", POROSITY_PROTOCOL[0][0],
        (POROSITY_PROTOCOL[0][0], POROSITY_PROTOCOL[-1][0]),
        "Soil looser or denser than assumed (bed regenerated with the deposition protocol giving this "
        "2D porosity): a looser bed dissipates more of the tangential motion, lowering vt_out and "
        "omega_out together at grazing incidence (omega_out stays near rolling, vt_out/R_b); vn_out and "
        "e_n barely move (measured, 60 R_m beds)."),
    "grain_shape": MechanismSpec(
        "grain_shape", "elongation", "-", 1.0, (1.0, 4.0),
        "Elongated grains (rigid clumps of discs, L/w uniform in [1, elongation]; 1 = discs; the beds "
        "are also denser, porosity about 0.12) interlock: lower vt_out and a changed omega_out, vn_out and "
        "e_n about unchanged; close to the porosity signature, with more bed-to-bed noise."),
    "soil_depth": MechanismSpec(
        "soil_depth", "depth", "m", _DEFAULT_DEPTH, (0.3, _DEFAULT_DEPTH),
        "A granular layer of thickness d over rigid rough bedrock (grains deeper than d frozen): "
        "less mass is mobilised, so a shallow layer returns more energy, raising vn_out and e_n, most "
        "at normal incidence."),
}


def _porosity_range() -> tuple[float, float]:
    return POROSITY_PROTOCOL[0][0], POROSITY_PROTOCOL[-1][0]


def deposition_protocol(porosity: float) -> tuple[float, float]:
    """Generation friction [deg] and deposition rolling friction [-] giving ``porosity``.

    Piecewise-linear interpolation of :data:`POROSITY_PROTOCOL`
    (measured on disc beds; the porosity a bed actually has is measured
    and reported with it).

    Examples
    --------
    >>> deposition_protocol(0.165)
    (0.0, 0.0)
    >>> deposition_protocol(0.201)
    (30.0, 0.0)
    """
    low, high = _porosity_range()
    check_range("soil.porosity", porosity, low, high)
    p, f, r = (np.array(c, dtype=float) for c in zip(*POROSITY_PROTOCOL))
    return float(np.interp(porosity, p, f)), float(np.interp(porosity, p, r))


def porosity_of_friction(generation_friction: float) -> float:
    """Expected porosity [-] of a frictional deposition without rolling (:data:`FRICTION_POROSITY`)."""
    f, p = zip(*FRICTION_POROSITY)
    return float(np.interp(generation_friction, f, p))


# -- the set-up -----------------------------------------------------------------
@dataclass(frozen=True)
class SoilSpec:
    """The soil of an impact-level set-up (TOML section ``[soil]``).

    Attributes
    ----------
    mean_radius : float
        Mean equivalent grain radius R_m [m].
    grain_shape : {"disc", "clump"}
        Grain shape.
    elongation : float
        Clumps: largest length/width L/w, drawn uniformly in [1, elongation] [-].
    porosity : float or None
        Target 2D porosity [-]; the bed is deposited with the protocol of
        :func:`deposition_protocol`. ``None``: use ``generation_friction``.
    generation_friction : float
        Friction angle during deposition [deg] when no porosity is given.
    depth_ratio : float
        Bed depth H / R_m [-].
    mass_ratio : float
        m_max / m_min of the grains [-].
    density : float
        Grain density [kg/m^3].
    young_modulus : float
        E [Pa].
    poisson : float
        nu [-].
    friction : float
        Contact friction angle phi [deg].
    restitution : float or None
        Normal restitution of the contacts [-]; ``None``: elastic Hertz-Mindlin.
    rolling_friction : float
        Rolling friction coefficient mu_roll of the contacts [-]; 0 for none.
    bedrock_depth : float or None
        Thickness d [m] of the granular layer over rigid bedrock; ``None``:
        the whole bed of depth H is granular (over the flat base).
    """

    mean_radius: float = 0.3
    grain_shape: str = "disc"
    elongation: float = 4.0
    porosity: float | None = None
    generation_friction: float = 0.0
    depth_ratio: float = 12.5
    mass_ratio: float = 10.0
    density: float = 2650.0
    young_modulus: float = 100e9
    poisson: float = 0.25
    friction: float = 30.0
    restitution: float | None = None
    rolling_friction: float = 0.0
    bedrock_depth: float | None = None

    @property
    def depth(self) -> float:
        """Bed depth H [m]."""
        return self.depth_ratio * self.mean_radius


@dataclass(frozen=True)
class BoulderSpec:
    """The boulder (TOML section ``[boulder]``): radius [m], density [kg/m^3].

    In a TOML file, ``rb_rm`` (R_b / R_m) may replace ``radius``; with
    neither, the radius is the soil's mean grain radius.
    """

    radius: float = 0.3
    density: float = 2650.0


@dataclass(frozen=True)
class SimulationSpec:
    """Simulation choices (TOML section ``[simulation]``).

    Attributes
    ----------
    width_ratio : float
        Bed width / R_m [-].
    seed : int
        Seed of the set-up; combined with :func:`simulate_impacts`' seed for
        every bed and impact point.
    points : int
        Impact points laid out per bed [-].
    max_time : float
        Simulated time after which a boulder still in contact is stuck [s].
    """

    width_ratio: float = 60.0
    seed: int = 1
    points: int = 50
    max_time: float = 1.0


_SECTIONS = {"soil": SoilSpec, "boulder": BoulderSpec, "simulation": SimulationSpec}


@dataclass(frozen=True)
class ImpactSetup:
    """An impact-level set-up: soil, boulder and simulation (``SETUP.toml``).

    Construction stores; :meth:`validate` (called by :meth:`from_toml`,
    :meth:`with_mechanism` and :func:`simulate_impacts`) raises
    :class:`InputError` naming the TOML key and its allowed range.

    Examples
    --------
    >>> setup = ImpactSetup().with_mechanism("contact_damping", 0.5)
    >>> setup.soil.restitution, setup.mechanism_value("contact_damping")
    (0.5, 0.5)
    """

    soil: SoilSpec = field(default_factory=SoilSpec)
    boulder: BoulderSpec = field(default_factory=BoulderSpec)
    simulation: SimulationSpec = field(default_factory=SimulationSpec)

    # -- reading --------------------------------------------------------------
    @classmethod
    def from_toml(cls, path) -> "ImpactSetup":
        """Read and validate a ``SETUP.toml`` (sections soil, boulder, simulation)."""
        path = Path(path)
        if not path.is_file():
            raise InputError("setup", str(path), "an existing TOML file")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise InputError("setup", str(path), f"valid TOML ({exc})") from None
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict) -> "ImpactSetup":
        """Build from a parsed TOML mapping; aliases depth [m] and rb_rm accepted."""
        unknown = sorted(set(data) - set(_SECTIONS))
        if unknown:
            raise InputError(unknown[0], "section", f"one of the sections {sorted(_SECTIONS)}")
        parts = {}
        for section, kind in _SECTIONS.items():
            raw = dict(data.get(section, {}))
            if section == "soil":
                if "depth" in raw:
                    if "depth_ratio" in raw:
                        raise InputError("soil.depth", raw["depth"], "either soil.depth or soil.depth_ratio")
                    radius = float(raw.get("mean_radius", SoilSpec.mean_radius))
                    check_range("soil.depth", raw["depth"], 0.0, math.inf, low_open=True, high_open=True)
                    raw["depth_ratio"] = float(raw.pop("depth")) / radius
                if "porosity" in raw and "generation_friction" in raw:
                    raise InputError("soil.porosity", raw["porosity"],
                                     "either soil.porosity or soil.generation_friction")
            if section == "boulder" and "radius" not in raw and "rb_rm" not in raw:
                raw["rb_rm"] = 1.0  # a boulder of the mean grain size unless told otherwise
            if section == "boulder" and "rb_rm" in raw:
                if "radius" in raw:
                    raise InputError("boulder.rb_rm", raw["rb_rm"], "either boulder.radius or boulder.rb_rm")
                mean_radius = float(data.get("soil", {}).get("mean_radius", SoilSpec.mean_radius))
                check_range("boulder.rb_rm", raw["rb_rm"], 0.5, 5.0)
                raw["radius"] = float(raw.pop("rb_rm")) * mean_radius
            names = {f.name for f in dataclasses.fields(kind)}
            for key in raw:
                if key not in names:
                    raise InputError(f"{section}.{key}", raw[key], f"one of the keys {sorted(names)}")
            parts[section] = kind(**raw)
        setup = cls(**parts)
        setup.validate()
        return setup

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    # -- validation -------------------------------------------------------------
    def validate(self) -> None:
        s, b, m = self.soil, self.boulder, self.simulation
        check_range("soil.mean_radius", s.mean_radius, 0.0, math.inf, low_open=True, high_open=True)
        if s.grain_shape not in ("disc", "clump"):
            raise InputError("soil.grain_shape", s.grain_shape, "'disc' or 'clump'")
        check_range("soil.elongation", s.elongation, *IMPACT_MECHANISMS["grain_shape"].allowed)
        if s.porosity is not None:
            check_range("soil.porosity", s.porosity, *_porosity_range())
        check_range("soil.generation_friction", s.generation_friction, 0.0, 90.0, high_open=True)
        check_range("soil.depth_ratio", s.depth_ratio, 2.0, 100.0)
        check_range("soil.mass_ratio", s.mass_ratio, 1.0, 100.0)
        check_range("soil.density", s.density, 0.0, math.inf, low_open=True, high_open=True)
        check_range("soil.young_modulus", s.young_modulus, 0.0, math.inf, low_open=True, high_open=True)
        check_range("soil.poisson", s.poisson, -1.0, 0.5, low_open=True, high_open=True)
        check_range("soil.friction", s.friction, 0.0, 90.0, high_open=True)
        if s.restitution is not None:
            check_range("soil.restitution", s.restitution, *IMPACT_MECHANISMS["contact_damping"].allowed)
        check_range("soil.rolling_friction", s.rolling_friction, *IMPACT_MECHANISMS["rolling_resistance"].allowed)
        if s.bedrock_depth is not None:
            check_range("soil.bedrock_depth", s.bedrock_depth, *self._depth_range())
        check_range("boulder.radius", b.radius, 0.5 * s.mean_radius, 5.0 * s.mean_radius)
        check_range("boulder.density", b.density, 0.0, math.inf, low_open=True, high_open=True)
        check_range("simulation.width_ratio", m.width_ratio, 10.0, 2000.0)
        if not isinstance(m.seed, int) or isinstance(m.seed, bool) or m.seed < 0:
            raise InputError("simulation.seed", m.seed, "an integer >= 0")
        if not isinstance(m.points, int) or isinstance(m.points, bool) or m.points < 1:
            raise InputError("simulation.points", m.points, "an integer >= 1")
        check_range("simulation.max_time", m.max_time, 0.0, 100.0, low_open=True)

    def _depth_range(self) -> tuple[float, float]:
        """Allowed layer thickness over bedrock [m]: one grain radius to H."""
        return self.soil.mean_radius, self.soil.depth

    # -- mechanisms ---------------------------------------------------------------
    def mechanism_value(self, name: str) -> float:
        """The set-up's current value of mechanism ``name``'s parameter."""
        s = _spec(name)
        soil = self.soil
        if s.name == "contact_damping":
            return 1.0 if soil.restitution is None else float(soil.restitution)
        if s.name == "rolling_resistance":
            return float(soil.rolling_friction)
        if s.name == "porosity":
            return float(soil.porosity) if soil.porosity is not None else \
                porosity_of_friction(soil.generation_friction)
        if s.name == "grain_shape":
            return 1.0 if soil.grain_shape == "disc" else float(soil.elongation)
        return soil.depth if soil.bedrock_depth is None else float(soil.bedrock_depth)

    def mechanism_spec(self, name: str) -> MechanismSpec:
        """:data:`IMPACT_MECHANISMS` [name] with this set-up's baseline and range."""
        s = _spec(name)
        allowed = self._depth_range() if s.name == "soil_depth" else s.allowed
        return dataclasses.replace(s, baseline=self.mechanism_value(name), allowed=allowed)

    def with_mechanism(self, name: str, value: float) -> "ImpactSetup":
        """This set-up with mechanism ``name`` set to ``value``.

        Raises :class:`InputError` for an unknown mechanism or a value
        outside its allowed range (:meth:`mechanism_spec`).
        """
        spec = self.mechanism_spec(name)
        check_range(f"{name}.{spec.parameter}", value, *spec.allowed)
        value = float(value)
        soil = self.soil
        if name == "contact_damping":
            soil = dataclasses.replace(soil, restitution=None if value >= 1.0 else value)
        elif name == "rolling_resistance":
            soil = dataclasses.replace(soil, rolling_friction=value)
        elif name == "porosity":
            soil = dataclasses.replace(soil, porosity=value)
        elif name == "grain_shape":
            soil = (dataclasses.replace(soil, grain_shape="disc") if value <= 1.0 else
                    dataclasses.replace(soil, grain_shape="clump", elongation=value))
        else:
            soil = dataclasses.replace(soil, bedrock_depth=None if value >= soil.depth else value)
        setup = dataclasses.replace(self, soil=soil)
        setup.validate()
        return setup

    # -- what the DEM gets -----------------------------------------------------------
    def contact_law(self, *, for_impact: bool) -> ContactLaw:
        """The DEM contact law: with the boulder's density and the candidate
        damping and rolling for impacts, plain for the bed's generation."""
        s = self.soil
        shear = s.young_modulus / (2.0 * (1.0 + s.poisson))
        if not for_impact:
            return ContactLaw(shear_modulus=shear, poisson_ratio=s.poisson, friction_deg=s.friction,
                              density=s.density)
        rolling = (None if s.rolling_friction <= 0.0 else
                   RollingResistance(ROLLING_STIFFNESS, ROLLING_DAMPING, s.rolling_friction))
        # the deck gives the boulder the impact law's density (the grains' masses come with the bed)
        return ContactLaw(shear_modulus=shear, poisson_ratio=s.poisson, friction_deg=s.friction,
                          density=self.boulder.density, restitution=s.restitution, rolling=rolling)

    def sample_settings(self, bed_seed: int) -> SampleSettings:
        """The :class:`SampleSettings` of the bed (bedrock applied afterwards).

        The porosity target is rounded to :data:`POROSITY_STEP` and the
        clumps' elongation to :data:`ELONGATION_STEP` before the bed is
        made, so that a fit probing nearby values shares beds (a bed's own
        porosity scatters by about 0.01 around its target anyway).
        """
        s = self.soil
        if s.porosity is not None:
            low, high = _porosity_range()
            target = min(max(round(s.porosity / POROSITY_STEP) * POROSITY_STEP, low), high)
            friction, rolling = deposition_protocol(target)
        else:
            friction, rolling = s.generation_friction, 0.0
        elongation = round(s.elongation / ELONGATION_STEP) * ELONGATION_STEP
        # clumps of elongation 1 are single discs, which fix rigid/small refuses: a disc bed
        shape = "disc" if s.grain_shape == "clump" and elongation <= 1.0 else s.grain_shape
        # disc beds ignore the clumps' aspect range: one canonical value, so that they share a key
        aspects = (1.0, max(1.0, elongation)) if shape == "clump" else SampleSettings.aspect_ratio_range
        return SampleSettings(grain_shape=shape, mean_radius=s.mean_radius, mass_ratio=s.mass_ratio,
                              depth_ratio=s.depth_ratio, width_ratio=self.simulation.width_ratio,
                              generation_friction_deg=friction, generation_rolling_friction=rolling,
                              aspect_ratio_range=aspects, seed=int(bed_seed),
                              contact=self.contact_law(for_impact=False))


def _spec(name: str) -> MechanismSpec:
    if name not in IMPACT_MECHANISMS:
        raise InputError("mechanism", name, f"one of {sorted(IMPACT_MECHANISMS)}")
    return IMPACT_MECHANISMS[name]


# -- seeds and keys ---------------------------------------------------------------
def bed_seed(setup: ImpactSetup, seed: int) -> int:
    """Seed of the bed for (set-up seed, call seed) [-], a 31-bit integer."""
    return int(np.random.SeedSequence([setup.simulation.seed, int(seed), 0]).generate_state(1)[0] >> 1)


def impact_points(setup: ImpactSetup, seed: int, n: int) -> np.ndarray:
    """Index of the bed's impact point of each of ``n`` impacts, drawn from the seeds."""
    rng = np.random.default_rng(np.random.SeedSequence([setup.simulation.seed, int(seed), 1]))
    return rng.integers(0, setup.simulation.points, size=n)


def _hash(payload) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:20]


def _template_hash(*names: str) -> str:
    return hashlib.sha256(b"".join(template_path(n).read_bytes() for n in names)).hexdigest()[:20]


# -- beds -------------------------------------------------------------------------
def _default_cache_dir() -> Path:
    root = os.environ.get("ROCKPIPE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "rockpipe"


def _publish(tmp: Path, final: Path) -> None:
    """Move a finished folder into place; a concurrent twin wins harmlessly."""
    try:
        os.rename(tmp, final)
    except OSError:
        if not (final / "sample.json").is_file():
            raise
        shutil.rmtree(tmp, ignore_errors=True)


def bed_for(setup: ImpactSetup, seed: int, cache_dir) -> Sample:
    """The bed of ``setup`` for ``seed``, generated once and cached.

    The generated bed is keyed on everything that shapes it (its
    :class:`SampleSettings`, the number of impact points, the deposition
    deck); a bedrock variant is derived from that bed (same surface) and
    cached beside it. Contact damping and rolling resistance do not enter the
    key: they act during impacts only.
    """
    beds = Path(cache_dir) / "impact-sim" / "beds"
    beds.mkdir(parents=True, exist_ok=True)
    settings = setup.sample_settings(bed_seed(setup, seed))
    key = _hash({"settings": settings.to_dict(), "points": setup.simulation.points,
                 "deck": _template_hash("settle.lmp")})
    folder = beds / key
    if not (folder / "sample.json").is_file():
        tmp = beds / f".{key}-{uuid.uuid4().hex[:8]}"
        log.info("generating bed %s (%s, seed %d)", key, settings.grain_shape, settings.seed)
        generate_sample(settings, tmp, n_points=setup.simulation.points)
        _publish(tmp, folder)
    sample = Sample.load(folder)
    if setup.soil.bedrock_depth is None:
        return sample
    ratio = setup.soil.bedrock_depth / setup.soil.mean_radius
    derived = beds / f"{key}-bedrock-{ratio!r}"
    if not (derived / "sample.json").is_file():
        tmp = beds / f".{derived.name}-{uuid.uuid4().hex[:8]}"
        with_bedrock(sample, ratio, tmp)
        _publish(tmp, derived)
    return Sample.load(derived)


# -- impacts in worker processes -----------------------------------------------------
_WORKERS: dict = {}     # per process: sample folder -> ImpactWorker (its LAMMPS instance)
_MAX_WORKERS_KEPT = 6   # each holds a LAMMPS instance (~ tens of MB)
_POOL: dict = {}


def _worker(folder: str):
    from ..campaign.worker import ImpactWorker

    if folder not in _WORKERS:
        while len(_WORKERS) >= _MAX_WORKERS_KEPT:
            _WORKERS.pop(next(iter(_WORKERS))).close()
        _WORKERS[folder] = ImpactWorker(folder)  # persistent for discs, fresh instances for clumps
    return _WORKERS[folder]


def run_impact_batch(folder: str, impacts: list[dict]) -> list[dict]:
    """Run impacts (ImpactSettings as dicts) on one bed; one row per impact.

    Runs in the calling process, keeping that process's LAMMPS instance for
    the bed across calls. A failed impact becomes a row with status
    ``"error"`` and NaN velocities; it never stops the batch.
    """
    worker = _worker(folder)
    rows = []
    for raw in impacts:
        raw = dict(raw)
        settings = ImpactSettings(**{k: v for k, v in raw.items() if k != "contact"},
                                  contact=ContactLaw.from_dict(raw["contact"]))
        start = time.perf_counter()
        try:
            r = worker.run(settings)
            vx, vy, rw = r.v_re
            rows.append({"vt_out": vx, "vn_out": vy, "omega_out": -rw / r.radius, "x_impact": r.x,
                         "status": r.status, "seconds": time.perf_counter() - start})
        except Exception as exc:  # one impact's failure never stops the batch
            log.warning("impact failed on %s: %s: %s", folder, type(exc).__name__,
                        str(exc).splitlines()[0] if str(exc) else "")
            if not isinstance(exc, RockpipeError):
                # e.g. an empty boulder dump (IndexError in the analysis): the instance's state is
                # unknown, so the next impact gets a fresh one
                _WORKERS.pop(folder).close()
                worker = _worker(folder)
            rows.append({"vt_out": math.nan, "vn_out": math.nan, "omega_out": math.nan, "x_impact": math.nan,
                         "status": "error", "seconds": time.perf_counter() - start})
    return rows


def _pool(n: int) -> ProcessPoolExecutor:
    """A process pool kept for the whole session: its LAMMPS instances stay warm."""
    if n not in _POOL:
        for old in list(_POOL):
            _POOL.pop(old).shutdown(cancel_futures=True)
        context = multiprocessing.get_context("spawn")  # no fork of a process holding LAMMPS/MPI
        _POOL[n] = ProcessPoolExecutor(max_workers=n, mp_context=context, initializer=_init_pool_process)
    return _POOL[n]


def _init_pool_process() -> None:
    """Close the process's LAMMPS instances (and their scratch folders) when it exits.

    A pool process ends through multiprocessing, which skips ``atexit``
    handlers but runs its own finalizers.
    """
    from multiprocessing import util

    util.Finalize(None, shutdown_workers, exitpriority=10)


@atexit.register
def shutdown_workers() -> None:
    """Close the worker pool and this process's LAMMPS instances."""
    for n in list(_POOL):
        _POOL.pop(n).shutdown(cancel_futures=True)
    for folder in list(_WORKERS):
        _WORKERS.pop(folder).close()


# -- the impact cache ---------------------------------------------------------------
_IMPACT_DECKS = ("impact.lmp", "campaign_setup.lmp", "campaign_impact.lmp", "campaign_reset.lmp")
_RESULT_COLUMNS = ["vt_out", "vn_out", "omega_out", "x_impact", "status"]


def _impact_key(settings: dict, decks: str) -> str:
    return _hash({"impact": settings, "decks": decks})


def _load_cache(folder: Path) -> pd.DataFrame:
    parts = sorted((folder / "impacts").glob("*.parquet"))
    if not parts:
        return pd.DataFrame(columns=["key", *_RESULT_COLUMNS]).set_index("key")
    table = pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)
    # an impact re-run after an error (simulate_impacts retries them) is read back, not its error
    table = table.sort_values("status", key=lambda status: status.eq("error"), kind="stable")
    return table.drop_duplicates("key", keep="first").set_index("key")


def _store_cache(folder: Path, rows: pd.DataFrame) -> None:
    out = folder / "impacts"
    out.mkdir(exist_ok=True)
    name = f"part-{uuid.uuid4().hex[:12]}"
    tmp = out / f".{name}.tmp"
    rows.to_parquet(tmp, index=False)
    os.replace(tmp, out / f"{name}.parquet")  # atomic: a reader never sees half a part


# -- the entry point -------------------------------------------------------------------
CONDITION_COLUMNS = ("v_in", "alpha_in", "omega_in")


def _check_conditions(conditions: pd.DataFrame, setup: ImpactSetup) -> None:
    missing = [c for c in CONDITION_COLUMNS if c not in conditions.columns]
    if missing:
        raise InputError("conditions", sorted(conditions.columns), f"a table with columns {list(CONDITION_COLUMNS)}"
                         f" (missing {missing})")
    ranges = {"v_in": (0.0, 200.0, True, False), "alpha_in": (0.0, 90.0, True, False),
              "omega_in": (-1000.0, 1000.0, False, False)}
    if "boulder_radius" in conditions.columns:
        r = setup.soil.mean_radius
        ranges["boulder_radius"] = (0.5 * r, 5.0 * r, False, False)
    for column, (low, high, low_open, high_open) in ranges.items():
        values = conditions[column].to_numpy()
        if column == "boulder_radius":  # optional per row: a blank means the set-up's radius
            values = values[pd.notna(values)]
        for value in values:
            check_range(column, value, low, high, low_open=low_open, high_open=high_open)


def impact_settings(setup: ImpactSetup, row, point: int) -> ImpactSettings:
    """DEM settings of one recorded condition (angle from the normal, CCW spin)."""
    radius = float(row["boulder_radius"]) if "boulder_radius" in row and pd.notna(row["boulder_radius"]) \
        else setup.boulder.radius
    return ImpactSettings(radius_ratio=radius / setup.soil.mean_radius, speed=float(row["v_in"]),
                          angle_deg=90.0 - float(row["alpha_in"]), spin=-float(row["omega_in"]),
                          point=int(point), max_time=setup.simulation.max_time,
                          contact=setup.contact_law(for_impact=True))


def wall_clear_point(sample: Sample, settings: ImpactSettings) -> int:
    """The impact point of ``settings``, moved downstream until the boulder starts clear of the wall.

    The boulder starts 1 mm before its first contact on its straight path
    (:func:`rockpipe.dem.impact.start_position`); at grazing incidence on a
    narrow bed that contact can be a grain by the upstream wall, so the
    boulder would start overlapping the wall (x < R_b) and the run blows up
    (measured on 20 R_m beds: alpha_in = 25 deg at the first 4 of 30 points
    started at x = 0.14-0.21 m for R_b = 0.3 m and left at 100-580 m/s). Such a
    point is replaced by the next one downstream whose start is at least
    R_b + 2 mm from the wall (the last point if none is) [-].
    """
    from ..dem.impact import start_position

    bed = sample._read_bed()[0]
    radius = settings.radius_ratio * sample.settings.mean_radius
    point = int(settings.point)
    while point < len(sample.impact_points) - 1:
        x, _ = start_position(bed, float(sample.impact_points[point]), radius, settings.angle_deg, settings.gap)
        if x >= radius + 2e-3:
            break
        point += 1
    return point


def simulate_impacts(setup: ImpactSetup, conditions: pd.DataFrame, *, seed: int = 0, cache_dir=None,
                     workers: int | None = None, progress: bool = False, bed_seed: int | None = None) -> pd.DataFrame:
    """Simulate one DEM impact per row of ``conditions`` on a bed of ``setup``.

    Parameters
    ----------
    setup : ImpactSetup
        Soil, boulder and simulation (with any mechanism switched on).
    conditions : DataFrame
        Columns ``v_in`` [m/s] in (0, 200], ``alpha_in`` [deg] in (0, 90]
        (from the surface), ``omega_in`` [rad/s] (positive rolling forward);
        optional ``boulder_radius`` [m] (else the set-up's) and ``id``.
    seed : int
        With the set-up's seed, fixes the bed (:func:`bed_seed`) and the
        impact point of each row (:func:`impact_points`): same seed, same
        numbers.
    bed_seed : int, optional
        Use the bed of this seed instead of ``seed``'s (the impact points
        still come from ``seed``): simulations of several mechanisms on the
        same beds (common random numbers) differ by the mechanism and the
        points only.
    cache_dir : path, optional
        Where beds and impacts are cached (``impact-sim/beds/<key>/``);
        default ``$ROCKPIPE_CACHE`` or ``~/.cache/rockpipe``. An impact
        already simulated on the same bed with the same settings is read
        back, not rerun.
    workers : int, optional
        Worker processes (1 or 2; at most 2 on these machines). ``None``:
        2 when at least 20 impacts are to run and the machine is not busy
        (1-minute load average below the core count), else 1 (in this
        process). With 2, a script calling this needs the usual
        ``if __name__ == "__main__":`` guard (the pool spawns processes).
    progress : bool
        Show a progress bar over the impacts run.

    Returns
    -------
    DataFrame
        The rows of ``conditions`` (same index) plus ``vt_out`` [m/s]
        (positive forward), ``vn_out`` [m/s] (positive away from the soil),
        ``omega_out`` [rad/s] (positive rolling forward), ``x_impact`` [m]
        and ``status`` (``ok``, ``stuck``, ``error`` or ``energy_gain``, see
        :func:`energy_gain`). ``attrs["impact_sim"]``
        records the seeds, the bed (folder, measured porosity), the set-up,
        the counts of cached and run impacts and the time per impact run.
    """
    if not isinstance(setup, ImpactSetup):
        raise InputError("setup", type(setup).__name__, "an ImpactSetup")
    setup.validate()
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise InputError("seed", seed, "an integer >= 0")
    if workers is not None and workers not in (1, 2):
        raise InputError("workers", workers, "1 or 2 (None: chosen from the number of impacts)")
    _check_conditions(conditions, setup)
    cache = Path(cache_dir) if cache_dir is not None else _default_cache_dir()
    started = time.perf_counter()
    if bed_seed is not None and (not isinstance(bed_seed, (int, np.integer)) or isinstance(bed_seed, bool)
                                 or bed_seed < 0):
        raise InputError("bed_seed", bed_seed, "an integer >= 0 (None: the seed's bed)")
    sample = bed_for(setup, int(seed if bed_seed is None else bed_seed), cache)
    bed_seconds = time.perf_counter() - started
    drawn = impact_points(setup, int(seed), len(conditions))
    requests = [impact_settings(setup, row, p) for (_, row), p in zip(conditions.iterrows(), drawn)]
    requests = [dataclasses.replace(r, point=wall_clear_point(sample, r)).to_dict() for r in requests]
    n_moved = int(sum(r["point"] != p for r, p in zip(requests, drawn)))
    decks = _template_hash(*_IMPACT_DECKS)
    keys = [_impact_key(r, decks) for r in requests]
    cached = _load_cache(sample.folder)
    first_request = {}
    for k, r in zip(keys, requests):
        first_request.setdefault(k, r)  # a repeated condition and point runs once
    # an impact that failed (LAMMPS error) is run again, not read back: the failure may have been this
    # machine's or an older rockpipe's (clump beds whose bodies outreached the ghost cutoff, session 12)
    failed = set(cached.index[cached["status"] == "error"])
    todo_keys = [k for k in first_request if k not in cached.index or k in failed]
    batch = [first_request[k] for k in todo_keys]
    n_workers = min(workers or _default_workers(len(batch)), 2, max(len(batch), 1))
    run_started = time.perf_counter()
    rows = _run(str(sample.folder), batch, n_workers, progress)
    run_seconds = time.perf_counter() - run_started
    if rows:
        new = pd.DataFrame(rows)
        new.insert(0, "key", todo_keys)
        _store_cache(sample.folder, new[["key", *_RESULT_COLUMNS, "seconds"]])
        cached = pd.concat([cached.drop(index=todo_keys, errors="ignore"), new.set_index("key")[_RESULT_COLUMNS]])
    out = conditions.copy()
    results = cached.loc[keys, _RESULT_COLUMNS]
    for column in _RESULT_COLUMNS:
        out[column] = results[column].to_numpy()
    for column in ("vt_out", "vn_out", "omega_out", "x_impact"):
        out[column] = out[column].astype(float)
    radii = (out["boulder_radius"].fillna(setup.boulder.radius) if "boulder_radius" in out
             else pd.Series(setup.boulder.radius, index=out.index))
    gained = (out["status"] == "ok") & energy_gain(out, radii.to_numpy(float))
    if gained.any():
        log.warning("%d impact(s) on %s left with more kinetic energy than they brought (DEM blow-up): "
                    "status 'energy_gain', left out", int(gained.sum()), sample.folder)
        out.loc[gained, "status"] = "energy_gain"
    out.attrs["impact_sim"] = {
        "seed": int(seed), "setup_seed": setup.simulation.seed, "bed_seed": sample.settings.seed,
        "bed_call_seed": int(seed if bed_seed is None else bed_seed),
        "bed": str(sample.folder), "bed_porosity": sample.porosity, "bed_n_grains": sample.n_grains,
        "bed_seconds": bed_seconds, "setup": setup.to_dict(), "rockpipe_version": __version__,
        "n_cached": len(keys) - len(batch), "n_run": len(batch), "workers": n_workers,
        "run_seconds": run_seconds,
        "ms_per_impact": 1000.0 * run_seconds / len(batch) if batch else math.nan,
        "n_not_ok": int((out["status"] != "ok").sum()), "n_points_moved_off_the_wall": n_moved,
    }
    return out


def _default_workers(n_impacts: int) -> int:
    """2 processes for 20 impacts or more on an idle machine, else 1.

    Measured on 2 cores with a load average near 9 (other jobs): 2 processes
    took 175 ms per impact against 145 ms for 1, so a busy machine gets 1.
    """
    cores = os.cpu_count() or 1
    try:
        busy = os.getloadavg()[0] >= cores
    except OSError:  # pragma: no cover - no load average on this platform
        busy = False
    return 2 if n_impacts >= 20 and cores >= 2 and not busy else 1


def _run(folder: str, batch: list[dict], n_workers: int, progress: bool) -> list[dict]:
    """Run ``batch`` on the bed in ``folder``, in order, split over worker processes."""
    if not batch:
        return []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(batch), desc="DEM impacts", unit="impact")
    try:
        if n_workers == 1:
            rows = []
            for start in range(0, len(batch), 10):  # chunks of 10 just for the progress bar
                rows += run_impact_batch(folder, batch[start:start + 10])
                if bar is not None:
                    bar.update(len(batch[start:start + 10]))
            return rows
        # interleaved chunks so that both processes get a share of slow (e.g. grazing) impacts
        chunk = max(1, min(10, math.ceil(len(batch) / (2 * n_workers))))
        pool = _pool(n_workers)
        futures = [pool.submit(run_impact_batch, folder, batch[s:s + chunk]) for s in range(0, len(batch), chunk)]
        rows = []
        for future in futures:
            part = future.result()
            rows += part
            if bar is not None:
                bar.update(len(part))
        return rows
    finally:
        if bar is not None:
            bar.close()


#: Largest kinetic energy a reflected boulder may keep, as a multiple of what it brought (plus
#: the work of gravity over one boulder radius); above it the DEM blew up.
ENERGY_GAIN_TOLERANCE = 1.1


def energy_gain(frame: pd.DataFrame, radius) -> np.ndarray:
    """Whether each impact left with more kinetic energy than it brought (a DEM blow-up).

    A disc boulder (I = m R^2 / 2) on a bed at rest cannot gain energy:
    ``v_out^2 + (R omega_out)^2 / 2 <= ENERGY_GAIN_TOLERANCE (v_in^2 + (R omega_in)^2 / 2) + 2 g R``
    (speeds [m/s], spins [rad/s], ``radius`` R [m], scalar or per row). Rows failing it
    are numerical explosions (one gave vt_out = 405 m/s for v_in = 8.8 m/s on a 20 R_m bed).
    """
    r = np.asarray(radius, float)
    e_in = frame["v_in"].to_numpy(float) ** 2 + 0.5 * (r * frame["omega_in"].to_numpy(float)) ** 2
    e_out = (frame["vt_out"].to_numpy(float) ** 2 + frame["vn_out"].to_numpy(float) ** 2
             + 0.5 * (r * frame["omega_out"].to_numpy(float)) ** 2)
    with np.errstate(invalid="ignore"):
        return e_out > ENERGY_GAIN_TOLERANCE * e_in + 2.0 * 9.81 * r


# -- signatures ----------------------------------------------------------------------------
def normal_restitution(frame: pd.DataFrame) -> pd.Series:
    """e_n = vn_out / (v_in sin alpha_in) [-], the normal coefficient of restitution."""
    return frame["vn_out"] / (frame["v_in"] * np.sin(np.radians(frame["alpha_in"])))


def signature(baseline: pd.DataFrame, candidate: pd.DataFrame, by=("alpha_in", "v_in")) -> pd.DataFrame:
    """Shift of the mean of each output, candidate minus baseline, per condition group.

    Rows are paired by position (same conditions). Returns, per group of
    ``by`` and per output (vt_out, vn_out, omega_out, e_n): ``shift`` (mean
    difference), ``se`` (its standard error from the paired differences)
    and ``spread`` (the baseline's standard deviation).
    """
    quantities = ("vt_out", "vn_out", "omega_out", "e_n")
    a = baseline.assign(e_n=normal_restitution(baseline)).reset_index(drop=True)
    b = candidate.assign(e_n=normal_restitution(candidate)).reset_index(drop=True)
    ok = (a["status"] == "ok") & (b["status"] == "ok")
    records = []
    for group, index in a[ok].groupby(list(by)).groups.items():
        group = group if isinstance(group, tuple) else (group,)
        for q in quantities:
            d = b.loc[index, q] - a.loc[index, q]
            records.append({**dict(zip(by, group)), "quantity": q, "n": int(len(d)), "shift": float(d.mean()),
                            "se": float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan,
                            "spread": float(a.loc[index, q].std(ddof=1)) if len(d) > 1 else math.nan})
    return pd.DataFrame(records)


__all__ = ["IMPACT_MECHANISMS", "MechanismSpec", "ImpactSetup", "SoilSpec", "BoulderSpec", "SimulationSpec",
           "simulate_impacts", "bed_for", "bed_seed", "impact_points", "impact_settings", "deposition_protocol",
           "normal_restitution", "signature", "run_impact_batch", "shutdown_workers", "energy_gain",
           "wall_clear_point"]
