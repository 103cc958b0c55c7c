"""Stochastic bouncing model (Bourrier et al., sections 3.2-3.4) fitted with Stan.

* :func:`fit_bouncing_model` -- fit to an impact table, returns arviz.InferenceData.
* :func:`r_coefficient`, :func:`r_summary` -- the R coefficient per point and component.
* :mod:`rockpipe.bouncing.data` -- Stan data (sufficient statistics) from a table.
* :mod:`rockpipe.bouncing.backends` -- PyStan 3 and CmdStanPy backends.
* :mod:`rockpipe.bouncing.simulate` -- tables simulated from known parameters.
* :func:`fit_library`, :class:`PosteriorLibrary` -- one fit per configuration, lookup, bounce law.
* :func:`compare_models`, :func:`simplified_check` -- PSIS-LOO and the R > 85 % check.
* :mod:`rockpipe.bouncing.plots` -- Figures 7-9; :mod:`rockpipe.bouncing.cli` -- ``rockpipe fit``.

See docs/bouncing.md.
"""

from .data import Priors, build_stan_data, select_impacts, sufficient_statistics
from .fit import ConvergenceError, choose_parametrization, fit_bouncing_model, load, save
from .r_coefficient import r_coefficient, r_summary
from .library import LibraryError, PosteriorLibrary, fit_library
from .compare import compare_models, pointwise_log_lik, simplified_check

__all__ = ["ConvergenceError", "LibraryError", "PosteriorLibrary", "Priors", "build_stan_data",
           "choose_parametrization", "compare_models", "fit_bouncing_model", "fit_library", "load",
           "pointwise_log_lik", "r_coefficient", "r_summary", "save", "select_impacts", "simplified_check",
           "sufficient_statistics"]
