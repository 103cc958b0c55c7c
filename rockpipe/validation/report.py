"""Self-contained HTML report (inline PNG figures) and ``metrics.json`` of a validation.

The page is written by rockpipe's one HTML writer (:mod:`rockpipe.report.html`): the title, the
rockpipe version, the data sources, then one section per :meth:`Report.text`, :meth:`Report.table`
and :meth:`Report.figure` call, in order.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rockpipe import __version__
from rockpipe.report.html import BulletList, Figure, HtmlReport, Paragraph, Section, Table, figure_png
from rockpipe.rundir import write_json_atomic

#: Significant digits of the numbers in the tables.
TABLE_DIGITS = 4


@dataclass
class Report:
    """Sections of a validation report, in order.

    Attributes
    ----------
    title : str
    citations : list of str
        Data sources, printed at the top (the data README asks for them).
    sections : list
        ``("text", heading, paragraphs)``, ``("table", heading, rows)``
        (rows: list of dicts) or ``("figure", heading, png bytes)``.
    """

    title: str
    citations: list = field(default_factory=list)
    sections: list = field(default_factory=list)

    def text(self, heading: str, *paragraphs: str) -> None:
        self.sections.append(("text", heading, list(paragraphs)))

    def table(self, heading: str, rows: list) -> None:
        self.sections.append(("table", heading, rows))

    def figure(self, heading: str, fig) -> None:
        """Add a matplotlib figure (rendered to PNG now, then closed)."""
        self.sections.append(("figure", heading, figure_png(fig, dpi=90)))


def _blocks(kind: str, heading: str, body) -> list:
    """The blocks of one section of :attr:`Report.sections`."""
    if kind == "text":
        return [Paragraph(p) for p in body]
    if kind == "table":
        return [Table.from_records(body, digits=TABLE_DIGITS)] if body else []
    if kind == "figure":
        return [Figure.from_png(body, alt=heading)]
    raise ValueError(f"unknown report section kind {kind!r}")


def html_report(report: Report) -> HtmlReport:
    """The :class:`~rockpipe.report.html.HtmlReport` of a validation report."""
    sections = [Section("Data sources", [BulletList(list(report.citations))])]
    sections += [Section(heading, _blocks(kind, heading, body)) for kind, heading, body in report.sections]
    return HtmlReport(report.title, subtitle=f"rockpipe {__version__}", sections=sections)


def render_html(report: Report) -> str:
    """The report as one HTML page (figures as base64 data URIs, no external file)."""
    return html_report(report).render()


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating, float)):
        return None if not math.isfinite(float(o)) else float(o)
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return o


def write_report(out_dir: str | Path, report: Report, metrics: dict) -> tuple[Path, Path]:
    """Write ``report.html`` and ``metrics.json`` (NaN -> null) into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    page = html_report(report).write(out / "report.html")
    mpath = out / "metrics.json"
    write_json_atomic(mpath, _jsonable(metrics))
    return page, mpath


def read_metrics(out_dir: str | Path) -> dict:
    """Read ``metrics.json`` back."""
    return json.loads((Path(out_dir) / "metrics.json").read_text())
