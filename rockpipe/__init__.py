"""rockpipe: physics-based rockfall hazard assessment.

The bounce physics comes from 2D discrete-element impact simulations
(LAMMPS) analysed with a stochastic bouncing model, after Bourrier, Nicot
and Darve, "Comparing numerical and experimental approaches for the
stochastic modeling of the bouncing of a boulder on a coarse soil".
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("rockpipe")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
