"""Sphinx helpers of rockpipe's docs: gallery image scrapers and the command-line reference.

* :class:`MatplotlibScraper` -- sphinx-gallery's matplotlib scraper, saving
  without the version stamp (same figure, same bytes).
* :class:`PngFileScraper` -- picks up the PNG files an example's code wrote
  under the gallery work folder (the pipeline stages save their own figures:
  ``figure6.png``, ``figure7.png``, ``map_frequency.png`` ...) and shows them
  in the example's page, unchanged.
* ``.. rockpipe-argparse:: module:function`` -- the help of an argparse
  parser and of every sub-command, one section each.

Both scrapers are plain classes with a ``__repr__`` so that Sphinx can
pickle the configuration (an unpicklable value is a warning, and the build
fails on warnings).
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
from pathlib import Path

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.util import logging
from sphinx.util.docutils import SphinxDirective
from sphinx.util.nodes import nested_parse_with_titles

#: Environment variables read by conf.py and the examples.
WORK_ENV = "ROCKPIPE_DOCS_WORK"
QUICK_ENV = "ROCKPIPE_DOCS_QUICK"
#: Help text width [characters]: fixed, so the page does not depend on the terminal.
HELP_WIDTH = 96


class MatplotlibScraper:
    """sphinx-gallery's matplotlib scraper with ``metadata={"Software": None}``."""

    def __call__(self, block, block_vars, gallery_conf):
        from sphinx_gallery.scrapers import matplotlib_scraper

        return matplotlib_scraper(block, block_vars, gallery_conf, metadata={"Software": None})

    def __repr__(self) -> str:
        return "rockpipe_docs.MatplotlibScraper()"


class PngFileScraper:
    """Show the PNG files written (or rewritten) under the work folder since the last block.

    Files are taken in path order after each code block; a file is shown
    again only if a later block rewrites it.
    """

    def __init__(self) -> None:
        self._seen: dict[Path, int] | None = None

    @staticmethod
    def _scan() -> dict[Path, int]:
        root = Path(os.environ.get(WORK_ENV, ""))
        if not root.is_dir():
            return {}
        return {p: p.stat().st_mtime_ns for p in sorted(root.rglob("*.png"))}

    def __call__(self, block, block_vars, gallery_conf):
        from sphinx_gallery.scrapers import figure_rst

        if self._seen is None:   # first call of the build: what is already there is old
            self._seen = {}
        now = self._scan()
        new = [p for p, t in now.items() if self._seen.get(p) != t]
        self._seen = now
        images = []
        for src, dest in zip(new, block_vars["image_path_iterator"]):
            shutil.copyfile(src, dest)
            images.append(dest)
        return figure_rst(images, gallery_conf["src_dir"])

    def start(self) -> None:
        """Forget the files of earlier builds (called when the build starts)."""
        self._seen = self._scan()

    def __repr__(self) -> str:
        return "rockpipe_docs.PngFileScraper()"


PNG_SCRAPER = PngFileScraper()


def _subcommands(parser: argparse.ArgumentParser):
    """(name, help, parser) of the direct sub-commands of ``parser``."""
    for action in parser._actions:                      # argparse keeps them there, and only there
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, helps.get(name) or "", sub


def _help(parser: argparse.ArgumentParser) -> str:
    parser.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=HELP_WIDTH)
    return parser.format_help()


def argparse_rst(parser: argparse.ArgumentParser, prog: str | None = None, level: int = 0) -> list[str]:
    """reST lines: one section per command, its one-line help and its ``--help`` text."""
    marks = "=-~^\"'"
    prog = prog or parser.prog
    lines: list[str] = []
    if level:
        lines += [f"``{prog}``", marks[min(level, len(marks) - 1)] * (len(prog) + 4), ""]
    lines += ["::", ""] + ["    " + line for line in _help(parser).splitlines()] + [""]
    for name, text, sub in _subcommands(parser):
        child = argparse_rst(sub, f"{prog} {name}", level + 1)
        if text:  # the one-line help goes under the section title
            at = child.index("::")
            child[at:at] = [text[0].upper() + text[1:] + ".", ""]
        lines += child
    return lines


class ArgparseDirective(SphinxDirective):
    """``.. rockpipe-argparse:: package.module:function`` (the function returns the parser)."""

    required_arguments = 1

    def run(self):
        module, _, func = self.arguments[0].partition(":")
        parser = getattr(importlib.import_module(module), func)()
        self.env.note_dependency(importlib.import_module(module).__file__)
        container = nodes.container()
        nested_parse_with_titles(self.state, StringList(argparse_rst(parser), source=self.arguments[0]),
                                 container)
        return container.children


def public_modules(package: str, exclude=()) -> list[str]:
    """Every importable module of ``package`` (not ``_private``, not ``__main__``), sorted."""
    import pkgutil

    root = importlib.import_module(package)
    names = [package] + [m.name for m in pkgutil.walk_packages(root.__path__, package + ".")]
    return sorted(n for n in names if not any(part.startswith("_") for part in n.split("."))
                  and not any(n == e or n.startswith(e + ".") for e in exclude))


def api_rst(package: str, exclude=()) -> list[str]:
    """reST lines: one section per package (its docstring), one sub-section per module (autodoc)."""
    lines: list[str] = []
    for name in public_modules(package, exclude):
        module = importlib.import_module(name)
        is_package = hasattr(module, "__path__")
        mark = "~" if name.count(".") >= 2 else "-"   # modules of a sub-package sit under it
        lines += [f"``{name}``", mark * (len(name) + 4), "", f".. automodule:: {name}"]
        if is_package:
            lines += ["   :no-members:"]
        lines += [""]
    return lines


class ApiDirective(SphinxDirective):
    """``.. rockpipe-api:: package`` with an optional ``:exclude:`` list of modules."""

    required_arguments = 1
    option_spec = {"exclude": lambda text: text.split()}

    def run(self):
        container = nodes.container()
        lines = api_rst(self.arguments[0], self.options.get("exclude", ()))
        nested_parse_with_titles(self.state, StringList(lines, source=self.arguments[0]), container)
        return container.children


class ColumnsDirective(SphinxDirective):
    """``.. rockpipe-columns:: module:SCHEMA`` -- a table of a ``{column: (dtype, unit)}`` schema.

    The content gives one ``column: meaning`` line per column; a column of
    the schema without a meaning, or a meaning for no column, is a warning
    (so the page cannot drift from the code).
    """

    required_arguments = 1
    has_content = True

    def run(self):
        module, _, name = self.arguments[0].partition(":")
        schema = getattr(importlib.import_module(module), name)
        meanings = {}
        for line in self.content:
            key, sep, text = line.partition(":")
            if sep:
                meanings[key.strip()] = text.strip()
        logger = logging.getLogger(__name__)
        for col in schema:
            if col not in meanings:
                logger.warning(f"{self.arguments[0]}: column {col!r} has no meaning in the page",
                               location=self.get_location())
        for col in meanings:
            if col not in schema:
                logger.warning(f"{self.arguments[0]}: {col!r} is not a column of the schema",
                               location=self.get_location())
        lines = [".. list-table::", "   :header-rows: 1", "   :widths: 18 10 8 64", "",
                 "   * - column", "     - type", "     - unit", "     - meaning"]
        for col, (dtype, unit) in schema.items():
            lines += [f"   * - ``{col}``", f"     - {dtype}", f"     - {unit or '(text)'}",
                      f"     - {meanings.get(col, '')}"]
        container = nodes.container()
        self.state.nested_parse(StringList(lines, source=self.arguments[0]), self.content_offset, container)
        return container.children


def _start(app):
    PNG_SCRAPER.start()


def setup(app):
    app.add_directive("rockpipe-argparse", ArgparseDirective)
    app.add_directive("rockpipe-api", ApiDirective)
    app.add_directive("rockpipe-columns", ColumnsDirective)
    app.connect("builder-inited", _start, priority=100)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
