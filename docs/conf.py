"""Sphinx configuration of the sb3-remaster documentation (``sphinx-build -W -b html docs OUT``)."""

import os
import re
import sys

# The packages from this checkout (an editable install finds them too)
sys.path.insert(0, os.path.abspath(".."))

import sb3_remaster  # noqa: E402

project = "sb3-remaster"
author = "sb3-remaster contributors"
copyright = "sb3-remaster contributors"
release = sb3_remaster.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# The results pages' data folders (figures, CSV files and their Markdown tables), the hand-written
# discussions that examples/paper_results.py appends to the generated results pages, and the build
exclude_patterns = [
    "_build",
    "results",
    "results_port_replay",
    "demo_sweep",
    "analysis_run/*/**",
    "*_discussion.md",
]

# MyST: heading anchors for the pages' links to sections (#heading-text)
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath"]

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-remaster {release}"

# Docstrings write shapes as Python does, "(seq_len, batch, *obs_shape)"; in reST a "*" before a
# name opens emphasis. Escape it there (outside inline literals), so that the shapes read as written.
_STARRED_NAME = re.compile(r"(?<=[(\[,] )\*(?=[A-Za-z_])|(?<=[(\[])\*(?=[A-Za-z_])")


def _escape_starred_names(app, what, name, obj, options, lines):  # noqa: ARG001 (Sphinx's signature)
    for index, line in enumerate(lines):
        parts = line.split("``")
        parts[::2] = [_STARRED_NAME.sub(r"\\*", part) for part in parts[::2]]
        lines[index] = "``".join(parts)


def setup(app):
    app.connect("autodoc-process-docstring", _escape_starred_names)
