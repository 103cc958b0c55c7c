"""Regular grids: geometry, :class:`Raster` and the ESRI ASCII grid writer.

Arrays are stored **south to north** (row 0 is the southern row, "y-up"),
so that ``data[j, i]`` is the value of the cell centred at
``(x0 + (i + 0.5) dx, y0 + (j + 0.5) dy)``. The ESRI ASCII format lists
rows north to south; :func:`write_esri_ascii` flips them. Rasters (ESRI ASCII
and GeoTIFF) are read by one reader, :func:`rockpipe.trajectory.io.read_raster`
(rasterio / GDAL).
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
