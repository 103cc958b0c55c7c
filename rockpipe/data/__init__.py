"""Data shipped with rockpipe: the fitted posterior library of the stochastic bouncing model.

``rockpipe/data/library/`` is a posterior library (the layout of
:mod:`rockpipe.bouncing.library`: ``index.json`` + one netCDF file per
node, plus ``provenance.json``) fitted by ``scripts/build_library.py`` to
rockpipe's own 2D DEM impact campaigns on dense beds (paper Table 1,
generation friction 0 deg) for disc and clump grains over a range of
R_b/R_m. Provenance and licence: ``rockpipe/data/README.md`` and
``docs/library.md``.

Examples
--------
>>> from rockpipe.bouncing.library import PosteriorLibrary
>>> from rockpipe.data import shipped_library_path
>>> lib = PosteriorLibrary.load(shipped_library_path())
>>> law = lib.to_bounce_law()                      # doctest: +SKIP
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

LIBRARY_FOLDER = "library"


def shipped_library_path() -> Path:
    """Folder of the shipped posterior library (``index.json``, ``*.nc``, ``provenance.json``).

    Returns
    -------
    pathlib.Path
        An existing folder inside the installed package; give it to
        :meth:`rockpipe.bouncing.library.PosteriorLibrary.load` or to a
        scenario's ``[bounce] library`` key.

    Raises
    ------
    FileNotFoundError
        When the package was installed without its data files.
    """
    path = Path(str(resources.files(__name__) / LIBRARY_FOLDER))
    if not (path / "index.json").is_file():
        raise FileNotFoundError(f"the shipped posterior library is missing from {path} "
                                "(rockpipe installed without its package data?)")
    return path


__all__ = ["LIBRARY_FOLDER", "shipped_library_path"]
