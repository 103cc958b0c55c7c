"""Self-contained HTML report (inline PNG figures) and ``metrics.json`` of a validation."""

from __future__ import annotations

import base64
import html
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rockpipe import __version__
from rockpipe.rundir import write_json_atomic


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
        import matplotlib.pyplot as plt

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
        plt.close(fig)
        self.sections.append(("figure", heading, buf.getvalue()))


def _cell(v) -> str:
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.4g}"
    return html.escape(str(v))


def render_html(report: Report) -> str:
    """The report as one HTML page (figures as base64 data URIs, no external file)."""
    out = ["<!DOCTYPE html><html><head><meta charset='utf-8'>",
           f"<title>{html.escape(report.title)}</title>",
           "<style>body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
           "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;padding:2px 6px;"
           "font-size:90%}th{background:#eee}.cite{font-size:90%;color:#333}</style></head><body>",
           f"<h1>{html.escape(report.title)}</h1>",
           f"<p class='cite'>rockpipe {html.escape(__version__)}</p><h2>Data sources</h2><ul class='cite'>"]
    out += [f"<li>{html.escape(c)}</li>" for c in report.citations]
    out.append("</ul>")
    for kind, heading, body in report.sections:
        out.append(f"<h2>{html.escape(heading)}</h2>")
        if kind == "text":
            out += [f"<p>{html.escape(p)}</p>" for p in body]
        elif kind == "table":
            if body:
                cols = list(dict.fromkeys(k for row in body for k in row))
                out.append("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "</tr>")
                out += ["<tr>" + "".join(f"<td>{_cell(row.get(c, ''))}</td>" for c in cols) + "</tr>" for row in body]
                out.append("</table>")
        elif kind == "figure":
            b64 = base64.b64encode(body).decode("ascii")
            out.append(f"<img alt='{html.escape(heading)}' src='data:image/png;base64,{b64}'>")
    out.append("</body></html>")
    return "\n".join(out)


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
    page = out / "report.html"
    page.write_text(render_html(report), encoding="utf-8")
    mpath = out / "metrics.json"
    write_json_atomic(mpath, _jsonable(metrics))
    return page, mpath


def read_metrics(out_dir: str | Path) -> dict:
    """Read ``metrics.json`` back."""
    return json.loads((Path(out_dir) / "metrics.json").read_text())
