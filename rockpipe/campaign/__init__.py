"""Impact campaigns: every impact of a grid on a sample, run fast and resumably.

* :mod:`.config` -- the campaign's TOML description, validated;
* :mod:`.worker` -- :class:`ImpactWorker`, one LAMMPS instance kept alive
  across the impacts of one sample (same numbers as ``run_impact``);
* :mod:`.database` -- the results table, one parquet part per chunk;
* :mod:`.run` -- :func:`run_campaign` on a local process pool, or on a Dask
  cluster through :mod:`.dask_backend` (``scheduler=ADDRESS``).
"""

from .config import CampaignConfig, load_config
from .database import COLUMNS, UNITS, load_database
from .run import run_campaign, summarize
from .worker import ImpactWorker

__all__ = ["CampaignConfig", "COLUMNS", "ImpactWorker", "UNITS", "load_config", "load_database",
           "run_campaign", "summarize"]
