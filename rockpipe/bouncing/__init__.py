"""Stochastic bouncing model (Bourrier et al., sections 3.2-3.4) fitted with Stan.

* :func:`fit_bouncing_model` -- fit to an impact table, returns arviz.InferenceData.
* :func:`r_coefficient`, :func:`r_summary` -- the R coefficient per point and component.
* :mod:`rockpipe.bouncing.data` -- Stan data (sufficient statistics) from a table.
* :mod:`rockpipe.bouncing.backends` -- PyStan 3 and CmdStanPy backends.
* :mod:`rockpipe.bouncing.simulate` -- tables simulated from known parameters.

See docs/bouncing.md.
"""

from .data import Priors, build_stan_data, select_impacts, sufficient_statistics
from .fit import ConvergenceError, choose_parametrization, fit_bouncing_model, load, save
from .r_coefficient import r_coefficient, r_summary

__all__ = ["ConvergenceError", "Priors", "build_stan_data", "choose_parametrization", "fit_bouncing_model",
           "load", "r_coefficient", "r_summary", "save", "select_impacts", "sufficient_statistics"]
