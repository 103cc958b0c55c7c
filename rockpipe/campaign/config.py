"""Description of an impact campaign, read from TOML.

A campaign runs, for every soil sample and every boulder size R_b/R_m (one
*configuration* each), every impact point x V_in x alpha_in x omega_in of
the grid: with the paper's Table 2 and 100 points, 15,000 impacts.

Example (every key but the samples is optional; defaults shown)::

    [campaign]
    engine = "auto"        # "auto": persistent instance for discs, fresh
                           # instance per impact for clumps; "persistent"; "fresh";
                           # "liggghts": one LIGGGHTS process per impact (disc beds)
    workers = 0            # 0: one worker process per core
    chunk_size = 50        # impacts per database part file
    n_points = 0           # 0: all of the sample's impact points

    [samples]
    folders = ["samples/dense"]          # existing sample folders, or:
    # seeds = [1, 2, 3]                  # generate one sample per seed ...
    # impact_points = 100                # ... with this many impact points
    # [samples.settings]                 # ... from these SampleSettings
    # width_ratio = 150.0
    # generation_friction_deg = 0.0

    [grid]
    radius_ratios = [1.0]
    speed = [5.0, 10.0, 15.0, 20.0, 25.0]              # [m/s]
    angle_deg = [0.0, 15.0, 30.0, 45.0, 60.0, 75.0]    # [deg]
    spin = [-6.0, -3.0, 0.0, 3.0, 6.0]                 # [rad/s]

    [impact]               # ImpactSettings fields other than the grid's
    gap = 1e-3
    max_time = 1.0
    free_flight = 5e-3
    output_every = 5
    timestep_scale = 1.0

    [contact]              # ContactLaw of the impacts; default: the sample's
    friction_deg = 30.0

Every error is an :class:`~rockpipe.errors.InputError` naming the dotted
key, e.g. ``grid.angle_deg[2]``; unknown keys are errors.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from ..checks import check_each, check_range
from ..dem.settings import RB_RATIO_RANGE, ContactLaw, ImpactSettings, RollingResistance, SampleSettings
from ..errors import InputError

#: The paper's Table 2.
DEFAULT_SPEEDS = (5.0, 10.0, 15.0, 20.0, 25.0)
DEFAULT_ANGLES = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
DEFAULT_SPINS = (-6.0, -3.0, 0.0, 3.0, 6.0)
ENGINES = ("auto", "persistent", "fresh", "liggghts")

_SECTIONS = ("campaign", "samples", "grid", "impact", "contact")
_CAMPAIGN_KEYS = ("engine", "workers", "chunk_size", "n_points")
_SAMPLES_KEYS = ("folders", "seeds", "impact_points", "settings")
_GRID_KEYS = ("radius_ratios", "speed", "angle_deg", "spin")
_IMPACT_KEYS = ("gap", "max_time", "free_flight", "output_every", "timestep_scale")
_SAMPLE_SETTING_KEYS = tuple(f.name for f in fields(SampleSettings) if f.name not in ("seed",))
_CONTACT_KEYS = tuple(f.name for f in fields(ContactLaw))
_ROLLING_KEYS = tuple(f.name for f in fields(RollingResistance))


@dataclass(frozen=True)
class SampleSpec:
    """One soil sample of the campaign: an existing folder, or how to make it."""

    sample_id: str
    folder: Path | None = None
    settings: SampleSettings | None = None
    impact_points: int = 100


@dataclass(frozen=True)
class CampaignConfig:
    """A validated campaign; build it with :func:`load_config` or :meth:`from_dict`."""

    samples: tuple[SampleSpec, ...]
    radius_ratios: tuple[float, ...] = (1.0,)
    speeds: tuple[float, ...] = DEFAULT_SPEEDS
    angles_deg: tuple[float, ...] = DEFAULT_ANGLES
    spins: tuple[float, ...] = DEFAULT_SPINS
    n_points: int | None = None
    engine: str = "auto"
    workers: int | None = None
    chunk_size: int = 50
    impact: dict = field(default_factory=dict)
    contact: ContactLaw | None = None
    source: dict = field(default_factory=dict, compare=False)

    @property
    def seeds(self) -> list[int]:
        return [s.settings.seed for s in self.samples if s.settings is not None]

    @classmethod
    def from_dict(cls, data: dict, base: Path | None = None) -> "CampaignConfig":
        """Validate a parsed TOML document; relative folders are taken from ``base``."""
        base = Path.cwd() if base is None else Path(base)
        _no_unknown(data, _SECTIONS, "")
        for name in _SECTIONS:
            if name in data and not isinstance(data[name], dict):
                raise InputError(name, data[name], "a table")
        camp = data.get("campaign", {})
        _no_unknown(camp, _CAMPAIGN_KEYS, "campaign.")
        engine = camp.get("engine", "auto")
        if engine not in ENGINES:
            raise InputError("campaign.engine", engine, f"one of {ENGINES}")
        workers = _int(camp, "workers", "campaign.workers", 0, 0, note="0: one worker process per core")
        chunk = _int(camp, "chunk_size", "campaign.chunk_size", 50, 1)
        n_points = _int(camp, "n_points", "campaign.n_points", 0, 0, note="0: all of the sample's impact points")

        samples = _samples(data.get("samples"), base)

        grid = data.get("grid", {})
        _no_unknown(grid, _GRID_KEYS, "grid.")
        # the ranges of ImpactSettings.validate(), which every impact of the grid goes through
        low, high = RB_RATIO_RANGE
        ratios = _numbers(grid, "radius_ratios", (1.0,), low, high, note="R_b/R_m")
        speeds = _numbers(grid, "speed", DEFAULT_SPEEDS, 0.0, 200.0, low_open=True, unit="m/s")
        angles = _numbers(grid, "angle_deg", DEFAULT_ANGLES, 0.0, 90.0, high_open=True, unit="deg")
        spins = _numbers(grid, "spin", DEFAULT_SPINS, -1000.0, 1000.0, unit="rad/s")

        impact = dict(data.get("impact", {}))
        _no_unknown(impact, _IMPACT_KEYS, "impact.")
        try:
            ImpactSettings(**impact).validate()
        except InputError as exc:
            raise InputError(f"impact.{exc.parameter}", exc.value, exc.allowed) from None
        except TypeError as exc:  # pragma: no cover - keys were checked
            raise InputError("impact", impact, str(exc)) from None

        contact = None
        if "contact" in data:
            contact = _contact(data["contact"], "contact.")
        return cls(samples=samples, radius_ratios=ratios, speeds=speeds, angles_deg=angles, spins=spins,
                   n_points=n_points or None, engine=engine, workers=workers or None, chunk_size=chunk,
                   impact=impact, contact=contact, source=data)

    def to_dict(self) -> dict:
        """JSON-able description (stored in the campaign metadata)."""
        return {
            "samples": [{"sample_id": s.sample_id, "folder": None if s.folder is None else str(s.folder),
                         "settings": None if s.settings is None else s.settings.to_dict(),
                         "impact_points": s.impact_points} for s in self.samples],
            "radius_ratios": list(self.radius_ratios), "speeds": list(self.speeds),
            "angles_deg": list(self.angles_deg), "spins": list(self.spins), "n_points": self.n_points,
            "engine": self.engine, "workers": self.workers, "chunk_size": self.chunk_size,
            "impact": dict(self.impact), "contact": None if self.contact is None else self.contact.to_dict(),
        }


def load_config(source: str | Path, *, text: bool = False) -> CampaignConfig:
    """Read a campaign TOML file (or a TOML string with ``text=True``)."""
    if text:
        raw, base = str(source), Path.cwd()
    else:
        path = Path(source)
        if not path.is_file():
            raise InputError("config", str(path), "an existing TOML file")
        raw, base = path.read_text(), path.resolve().parent
    try:
        data = tomllib.loads(raw)
    except tomllib.TOMLDecodeError as exc:
        raise InputError("config", str(source) if not text else "<text>", f"valid TOML ({exc})") from None
    return CampaignConfig.from_dict(data, base)


# -- helpers ---------------------------------------------------------------
def _no_unknown(table: dict, known: tuple[str, ...], prefix: str) -> None:
    for key in table:
        if key not in known:
            raise InputError(f"{prefix}{key}", table[key], f"a known key ({', '.join(known)})")


def _int(table: dict, key: str, dotted: str, default: int, minimum: int, note: str = "") -> int:
    return check_range(dotted, table.get(key, default), minimum, integer=True, note=note)


def _numbers(table: dict, key: str, default, low: float, high: float, **range_kw) -> tuple[float, ...]:
    """The list ``grid.<key>`` (or ``default``): distinct numbers in [low, high] (``range_kw``: see check_range)."""
    if key not in table:
        return tuple(float(v) for v in default)
    values = check_each(f"grid.{key}", table[key], low, high, **range_kw)
    if len(set(values)) != len(values):
        raise InputError(f"grid.{key}", values, "distinct values")
    return tuple(float(v) for v in values)


def _contact(table, prefix: str) -> ContactLaw:
    if not isinstance(table, dict):
        raise InputError(prefix.rstrip("."), table, "a table")
    _no_unknown(table, _CONTACT_KEYS, prefix)
    table = dict(table)
    rolling = table.pop("rolling", None)
    if rolling is not None:
        if not isinstance(rolling, dict):
            raise InputError(f"{prefix}rolling", rolling, "a table")
        _no_unknown(rolling, _ROLLING_KEYS, f"{prefix}rolling.")
        rolling = RollingResistance(**rolling)
    law = ContactLaw(**table, rolling=rolling)
    try:
        law.validate()
    except InputError as exc:
        raise InputError(f"{prefix}{exc.parameter}", exc.value, exc.allowed) from None
    return law


def _samples(table, base: Path) -> tuple[SampleSpec, ...]:
    if table is None:
        raise InputError("samples", None, "a [samples] table with 'folders' or 'seeds'")
    if not isinstance(table, dict):
        raise InputError("samples", table, "a table")
    _no_unknown(table, _SAMPLES_KEYS, "samples.")
    folders, seeds = table.get("folders"), table.get("seeds")
    if (folders is None) == (seeds is None):
        raise InputError("samples", sorted(table), "exactly one of 'folders' or 'seeds'")
    if folders is not None:
        for key in ("settings", "impact_points"):
            if key in table:
                raise InputError(f"samples.{key}", table[key], "only with 'seeds' (generated samples)")
        if not isinstance(folders, list) or not folders:
            raise InputError("samples.folders", folders, "a non-empty list of sample folders")
        specs = []
        for i, f in enumerate(folders):
            if not isinstance(f, str) or not f:
                raise InputError(f"samples.folders[{i}]", f, "a folder path")
            path = (base / f).resolve()
            if not (path / "sample.json").is_file():
                raise InputError(f"samples.folders[{i}]", f, "an existing sample folder (with sample.json)")
            specs.append(SampleSpec(sample_id=path.name, folder=path))
        ids = [s.sample_id for s in specs]
        if len(set(ids)) != len(ids):
            raise InputError("samples.folders", folders, "folders with distinct names (the sample ids)")
        return tuple(specs)
    seeds = check_each("samples.seeds", seeds, 0, integer=True)
    if len(set(seeds)) != len(seeds):
        raise InputError("samples.seeds", seeds, "distinct seeds")
    n_layout = _int(table, "impact_points", "samples.impact_points", 100, 1)
    raw = dict(table.get("settings", {}))
    if not isinstance(table.get("settings", {}), dict):
        raise InputError("samples.settings", table["settings"], "a table")
    _no_unknown(raw, _SAMPLE_SETTING_KEYS, "samples.settings.")
    if "contact" in raw:
        raw["contact"] = _contact(raw["contact"], "samples.settings.contact.")
    if "aspect_ratio_range" in raw:
        raw["aspect_ratio_range"] = tuple(raw["aspect_ratio_range"])
    specs = []
    for s in seeds:
        settings = SampleSettings(**raw, seed=s)
        try:
            settings.validate()
        except InputError as exc:
            raise InputError(f"samples.settings.{exc.parameter}", exc.value, exc.allowed) from None
        specs.append(SampleSpec(sample_id=f"seed{s}", settings=settings, impact_points=n_layout))
    return tuple(specs)
