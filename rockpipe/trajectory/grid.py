"""Regular grids: geometry, ESRI ASCII grid reader and writer.

Arrays are stored **south to north** (row 0 is the southern row, "y-up"),
so that ``data[j, i]`` is the value of the cell centred at
``(x0 + (i + 0.5) dx, y0 + (j + 0.5) dy)``. The ESRI ASCII format lists
rows north to south; :func:`read_esri_ascii` and :func:`write_esri_ascii`
flip them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rockpipe.errors import InputError


@dataclass(frozen=True)
class GridSpec:
    """Geometry of a regular, axis-aligned grid of cells.

    Parameters
    ----------
    x0, y0 : float
        Lower-left corner of the lower-left cell [m].
    dx, dy : float
        Cell size along x and y [m].
    ncols, nrows : int
        Number of cells along x and y [-].
    """

    x0: float
    y0: float
    dx: float
    dy: float
    ncols: int
    nrows: int

    @property
    def shape(self) -> tuple[int, int]:
        """Array shape ``(nrows, ncols)`` [-]."""
        return (self.nrows, self.ncols)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates ``(xc [ncols], yc [nrows])`` [m]."""
        return (self.x0 + (np.arange(self.ncols) + 0.5) * self.dx,
                self.y0 + (np.arange(self.nrows) + 0.5) * self.dy)

    def index(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices of points.

        Parameters
        ----------
        x, y : array_like
            Point coordinates [m].

        Returns
        -------
        i, j : ndarray of int
            Column and row (south to north) indices [-].
        inside : ndarray of bool
            Whether the point lies on the grid.
        """
        i = np.floor((np.asarray(x, float) - self.x0) / self.dx).astype(np.int64)
        j = np.floor((np.asarray(y, float) - self.y0) / self.dy).astype(np.int64)
        inside = (i >= 0) & (i < self.ncols) & (j >= 0) & (j < self.nrows)
        return i, j, inside


@dataclass
class Raster:
    """A grid of values (``data`` south to north, NaN where no data).

    Parameters
    ----------
    data : ndarray, shape (nrows, ncols)
        Values, row 0 = south [unit of the variable].
    spec : GridSpec
        Geometry.
    crs : object, optional
        Coordinate reference system of the source (a ``rasterio.crs.CRS`` for a
        GeoTIFF, a string such as ``"EPSG:2056"`` from a scenario, or None).
    """

    data: np.ndarray
    spec: GridSpec
    crs: object = None

    def sample(self, x, y, fill=np.nan) -> np.ndarray:
        """Value of the cell containing each point (nearest-cell lookup); ``fill`` outside."""
        i, j, inside = self.spec.index(x, y)
        out = np.full(np.shape(i), fill, dtype=float)
        out[inside] = self.data[j[inside], i[inside]]
        return out


_KEYS = {"ncols", "nrows", "xllcorner", "xllcenter", "yllcorner", "yllcenter", "cellsize",
         "nodata_value", "dx", "dy"}


def read_esri_ascii(path: str | Path) -> Raster:
    """Read an ESRI ASCII grid (``.asc``).

    Header keywords (case-insensitive): ``ncols``, ``nrows``, ``xllcorner``
    or ``xllcenter``, ``yllcorner`` or ``yllcenter``, ``cellsize`` (or the
    common extension ``dx``/``dy``), optional ``NODATA_value``. Data rows
    run north to south. Cells equal to NODATA_value become NaN.

    Parameters
    ----------
    path : str or Path
        File to read.

    Returns
    -------
    Raster
        Data south to north [file unit, m for a DEM] and geometry [m].
    """
    header: dict[str, float] = {}
    with open(path, "r") as fh:
        lines = fh.read().splitlines()
    k = 0
    while k < len(lines):
        parts = lines[k].split()
        if not parts:
            k += 1
            continue
        key = parts[0].lower()
        if key not in _KEYS:
            break
        if len(parts) < 2:
            raise InputError(f"{path}: header {parts[0]}", lines[k], "a keyword followed by a value")
        header[key] = float(parts[1])
        k += 1
    for req in ("ncols", "nrows"):
        if req not in header:
            raise InputError(f"{path}: header", sorted(header), f"a '{req}' entry")
    ncols, nrows = int(header["ncols"]), int(header["nrows"])
    if "cellsize" in header:
        dx = dy = header["cellsize"]
    elif "dx" in header and "dy" in header:
        dx, dy = header["dx"], header["dy"]
    else:
        raise InputError(f"{path}: header", sorted(header), "'cellsize' (or 'dx' and 'dy')")
    if "xllcorner" in header:
        x0 = header["xllcorner"]
    elif "xllcenter" in header:
        x0 = header["xllcenter"] - 0.5 * dx
    else:
        raise InputError(f"{path}: header", sorted(header), "'xllcorner' or 'xllcenter'")
    if "yllcorner" in header:
        y0 = header["yllcorner"]
    elif "yllcenter" in header:
        y0 = header["yllcenter"] - 0.5 * dy
    else:
        raise InputError(f"{path}: header", sorted(header), "'yllcorner' or 'yllcenter'")
    values = np.array(" ".join(lines[k:]).split(), dtype=float)
    if values.size != ncols * nrows:
        raise InputError(f"{path}: number of values", int(values.size), f"ncols * nrows = {ncols * nrows}")
    data = values.reshape(nrows, ncols)[::-1].copy()        # north-to-south -> south-to-north
    if "nodata_value" in header:
        data[data == header["nodata_value"]] = np.nan
    return Raster(data, GridSpec(x0, y0, dx, dy, ncols, nrows))


def write_esri_ascii(path: str | Path, raster: Raster, nodata: float = -9999.0, fmt: str = "%.6g") -> None:
    """Write a raster as ESRI ASCII grid (NaN written as ``nodata``).

    Parameters
    ----------
    path : str or Path
        Output file.
    raster : Raster
        Data (south to north) and geometry [m]; requires ``dx == dy``.
    nodata : float
        NODATA_value written for NaN cells.
    fmt : str
        printf-style format of the values.
    """
    s = raster.spec
    if not np.isclose(s.dx, s.dy):
        raise InputError("cell size", (s.dx, s.dy), "square cells for the ESRI ASCII format")
    data = np.where(np.isnan(raster.data), nodata, raster.data)[::-1]
    with open(path, "w") as fh:
        fh.write(f"ncols {s.ncols}\nnrows {s.nrows}\nxllcorner {s.x0!r}\nyllcorner {s.y0!r}\n"
                 f"cellsize {s.dx!r}\nNODATA_value {nodata:g}\n")
        np.savetxt(fh, data, fmt=fmt)
