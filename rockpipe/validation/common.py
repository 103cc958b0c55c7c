"""What the three validations share: citations, the data folder, the bounce law and its soil rule."""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rockpipe.errors import InputError

log = logging.getLogger(__name__)

#: Citations, as ../shared/data/README.md asks (one entry per data set).
CITATIONS = {
    "authume": ("Authume quarry rockfall tests (France, C2ROP project): public data set accompanying Garcia, Villard, "
                "Richefeu, Daudon (2022), 'Comparison of full-scale rockfall tests with 3D complex-shaped discrete "
                "element simulations', Engineering Geology 310, 106855, and Bourrier et al. (2021), Landslides 18, "
                "639-654 (repository 'AuthumeQuarryRockfalls_Data-in-Brief'). rockable_simulated_endpoints.csv: "
                "derived from the authors' published Rockable trajectory files."),
    "chant_sura": ("Chant Sura induced rockfall (Switzerland, SLF): EnviDat, doi 10.16904/envidat.174 (WSL data "
                   "policy). Processed subsets by the open-source project rust_rockfall; contact events are "
                   "flight-segment boundaries (proxies, not instrumented impacts)."),
    "tschamut": ("Repetitive trajectory testing in Tschamut 2014 (Switzerland, WSL): Volkwein, A., Gerber, W. (2018), "
                 "EnviDat, doi 10.16904/envidat.34, licence ODbL with DbCL. Processed by rust_rockfall; terrain.asc "
                 "is a 5 m proxy (trend plane + IDW residuals), not an official DEM."),
}


def default_data_dir() -> Path:
    """``../shared/data`` beside the repository root (the checkout holding this package)."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def dataset_dir(data_dir: str | Path, name: str) -> Path:
    """The folder of one data set inside ``data_dir``, or a clear error."""
    folder = {"authume": "authume", "chant_sura": "chant_sura_2020", "tschamut": "tschamut_2014"}[name]
    p = Path(data_dir) / folder
    if not p.is_dir():
        raise InputError("--data-dir", str(data_dir), f"a folder holding {folder}/ (see ../shared/data/README.md)")
    return p


@dataclass
class LawChoice:
    """The bounce law used and where it came from.

    Attributes
    ----------
    law : MatrixBounceLaw
    source : str
        ``"posterior library <path>"`` or ``"default_test_law() (synthetic)"``.
    shapes : tuple of str
        Fitted grain shapes.
    """

    law: object
    source: str
    shapes: tuple

    def rb_rm_range(self, shape: str) -> tuple[float, float]:
        return self.law.rb_rm_range(shape)


def library_candidates() -> list[Path]:
    """Posterior libraries shipped in ``rockpipe/data`` (folders with an ``index.json``)."""
    root = Path(__file__).resolve().parents[1] / "data"
    if not root.is_dir():
        return []
    return sorted({p.parent for p in root.rglob("index.json")})


def choose_law(library: str | Path | None = None) -> LawChoice:
    """The bounce law of the validations.

    Rule: an explicit ``library`` folder; else the first posterior library
    in ``rockpipe/data``; else :func:`rockpipe.trajectory.default_test_law`
    (synthetic values, identical at every node: the zones then differ only
    by name). The choice is written into every report.
    """
    from rockpipe.trajectory import default_test_law

    cand = [Path(library)] if library is not None else library_candidates()
    for path in cand:
        try:
            from rockpipe.bouncing.library import PosteriorLibrary
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                law = PosteriorLibrary.load(path).to_bounce_law()
            return LawChoice(law, f"posterior library {path}", tuple(law.shapes))
        except Exception as exc:  # a half-written library must not stop the validation when not asked for
            if library is not None:
                raise InputError("--library", str(library), f"a posterior library folder ({exc})") from None
            log.warning("skipping library %s: %s", path, exc)
    law = default_test_law()
    return LawChoice(law, "default_test_law() (synthetic placeholder: no fitted posterior library found)",
                     tuple(law.shapes))


def pick_shape(choice: LawChoice, preferred: str) -> str:
    """``preferred`` if fitted, else ``"disc"`` if fitted, else the first fitted shape."""
    for s in (preferred, "disc"):
        if s in choice.shapes:
            return s
    return choice.shapes[0]


def soil_for_ratio(choice: LawChoice, shape: str, rb: float, target_ratio: float):
    """Soil whose mean grain radius puts a boulder of radius ``rb`` [m] at ``target_ratio`` R_b/R_m.

    The ratio is clamped to the law's fitted range for ``shape`` first, so
    the chosen soil is always inside the fitted domain for that boulder.
    """
    from rockpipe.trajectory import SoilParams

    lo, hi = choice.rb_rm_range(shape)
    r = float(np.clip(target_ratio, lo, hi))
    return SoilParams(rb / r, shape, {"rb_rm_target": r})
