"""Sphinx configuration of rockpipe's documentation.

Build with ``./run.sh docs`` (every figure regenerated at the documented
sizes) or ``./run.sh docs --quick`` (the same examples on smaller runs, for
CI); both fail on any warning. The gallery examples (``examples/gallery``)
read two environment variables, set here when absent:

* ``ROCKPIPE_DOCS_QUICK`` -- ``1`` for the quick sizes;
* ``ROCKPIPE_DOCS_WORK`` -- the folder where the examples run their
  simulations (``docs/_build/gallery-work[-quick]``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import rockpipe  # noqa: E402
import rockpipe_docs  # noqa: E402

quick = os.environ.get(rockpipe_docs.QUICK_ENV, "0") not in ("", "0")
os.environ.setdefault(rockpipe_docs.QUICK_ENV, "1" if quick else "0")
os.environ.setdefault(rockpipe_docs.WORK_ENV,
                      str(HERE / "_build" / ("gallery-work-quick" if quick else "gallery-work")))

# -- project -----------------------------------------------------------------
project = "rockpipe"
author = "rockpipe developers"
copyright = "rockpipe developers, GPL-2.0-or-later"   # no year: the same text in every build
version = release = rockpipe.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "rockpipe_docs",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "**.ipynb_checkpoints", "auto_examples/*.ipynb", "auto_examples/*.py",
                    "auto_examples/*.zip", "auto_examples/*.md5", "auto_examples/*.json"]
html_static_path = ["_static"]
html_css_files = ["rockpipe.css"]
html_theme = "alabaster"
html_title = f"rockpipe {release}"
html_last_updated_fmt = None        # no build date in the pages
html_show_sphinx = False
html_theme_options = {"description": "Physics-based rockfall hazard assessment", "page_width": "1100px",
                      "sidebar_width": "230px", "fixed_sidebar": True}

# -- MyST: the module pages docs/*.md, as they are --------------------------------
myst_heading_anchors = 3            # campaign.md links to its own '#running-on-a-dask-cluster'

# -- autodoc + numpydoc -------------------------------------------------------------------
autodoc_default_options = {"members": True, "member-order": "bysource"}
autodoc_typehints = "none"          # the docstrings give types and units
autodoc_inherit_docstrings = False
numpydoc_show_class_members = False  # members come from autodoc; no autosummary stubs
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

# -- sphinx-gallery ----------------------------------------------------------------------
matplotlib.rcParams["svg.hashsalt"] = "rockpipe-docs"   # stable ids if a figure is ever saved as SVG
sphinx_gallery_conf = {
    "examples_dirs": ["../examples/gallery"],
    "gallery_dirs": ["auto_examples"],
    "filename_pattern": r"/plot_",
    "within_subsection_order": "FileNameSortKey",
    "image_scrapers": (rockpipe_docs.MatplotlibScraper(), rockpipe_docs.PNG_SCRAPER),
    "abort_on_example_error": True,
    "only_warn_on_example_error": False,
    "download_all_examples": False,
    "remove_config_comments": True,
    "show_memory": False,
    "capture_repr": (),
    "line_numbers": False,
    "min_reported_time": 1e9,       # no per-example timing table: the pages stay the same
    "show_signature": False,
    "write_computation_times": False,
}
