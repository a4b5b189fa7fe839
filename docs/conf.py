"""Sphinx configuration of spacedeform's documentation (``make docs``: HTML in docs/_build/html)."""
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # the examples draw headless

sys.path.insert(0, str(Path(__file__).parent / "_ext"))

import spacedeform  # noqa: E402
from gallery_order import gallery_position  # noqa: E402
from sphinx_gallery.sorting import FunctionSortKey  # noqa: E402

project = "spacedeform"
author = "the spacedeform authors"
copyright = "2026, the spacedeform authors"
release = version = spacedeform.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "public_api",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "examples/GALLERY_HEADER.rst", "**/sg_execution_times.rst"]
nitpicky = False
suppress_warnings = ["config.cache"]  # sphinx-gallery's configuration holds functions

# autodoc / numpydoc: the reference is written from the docstrings (docs/_ext/public_api.py)
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"
autosummary_generate = False
numpydoc_show_class_members = False
numpydoc_xref_param_type = False
numpydoc_validation_checks = set()

# MyST: the user guide is Markdown, readable on a forge without building
myst_enable_extensions = ["colon_fence", "deflist", "dollarmath"]
myst_heading_anchors = 3

# sphinx-gallery: every example is executed at each build; an error stops the build
sphinx_gallery_conf = {
    "examples_dirs": "examples",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/",
    "abort_on_example_error": True,
    "download_all_examples": False,
    "remove_config_comments": True,
    "matplotlib_animations": False,
    "within_subsection_order": FunctionSortKey(gallery_position, "GALLERY_ORDER"),
    "show_memory": False,
    "plot_gallery": "True",
}

html_theme = "pydata_sphinx_theme"
html_title = f"spacedeform {release}"
html_static_path = ["_static"]
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "footer_start": ["copyright"],
    "footer_end": ["sphinx-version"],
    "header_links_before_dropdown": 6,
}
html_show_sourcelink = False
