"""3D rockfall trajectories with the stochastic bouncing model (paper section 4.2).

* :mod:`.grid` -- grid geometry, ESRI ASCII writer.
* :mod:`.terrain` -- triangulated terrain (DEM or mesh) with a bucket grid.
* :mod:`.ballistic` -- exact parabola / terrain first intersection.
* :mod:`.bounce` -- bounce-law protocol, matrix and classical laws, deviation, 3D reflection.
* :mod:`.zones` -- soil zones and release.
* :mod:`.engine` -- :func:`simulate` and :class:`SimulationResult`.
* :mod:`.kernel`, :mod:`.fast` -- the compiled kernel (flight, impacts, rolling phase) and its driver (threads, Dask).
* :mod:`.extensions` -- optional physics: air drag, forests, zone dissipation, rough terrain.
* :mod:`.io` -- GeoTIFF (rasterio) and mesh (meshio) terrains, GeoJSON zones, lines and release areas.
* :mod:`.scenario` -- scenario TOML files (:func:`load_scenario`).
* :mod:`.outputs` -- the run folder (:func:`write_outputs`).
* :mod:`.cli` -- ``rockpipe trajectory run``.

See docs/trajectory.md.
"""

from .bounce import (DEVIATION_CLASSES, BounceLaw, ClassicalBounceLaw, MatrixBounceLaw, default_test_law,
                     reflect, sample_deviation)
from .engine import REASONS, SimulationResult, cell_statistics, simulate
from .grid import GridSpec, Raster, write_esri_ascii
from .terrain import TriSurface, read_mesh, surface_from_dem, surface_from_mesh
from .zones import Release, SoilParams, Zones
from .io import read_esri_ascii, read_raster, read_terrain, write_geotiff, zones_from_geojson
from .extensions import AirDrag, Extensions, Forest, ZoneDissipation, roughen_terrain
from .scenario import Scenario, load_scenario
from .outputs import write_outputs

__all__ = ["BounceLaw", "ClassicalBounceLaw", "DEVIATION_CLASSES", "GridSpec", "MatrixBounceLaw", "REASONS",
           "Raster", "Release", "SimulationResult", "SoilParams", "TriSurface", "Zones", "cell_statistics",
           "default_test_law", "read_esri_ascii", "read_mesh", "reflect", "sample_deviation", "simulate",
           "surface_from_dem", "surface_from_mesh", "write_esri_ascii", "read_raster", "read_terrain",
           "write_geotiff", "zones_from_geojson", "Scenario", "load_scenario", "write_outputs", "AirDrag",
           "Extensions", "Forest", "ZoneDissipation", "roughen_terrain"]
