"""A self-contained HTML report: inline CSS, PNG figures as base64 data URIs, no JavaScript.

Build a :class:`HtmlReport` from blocks (:class:`Paragraph`, :class:`KeyValues`,
:class:`Table`, :class:`Figure`, :class:`Note`, :class:`Link`, :class:`BulletList`)
grouped in :class:`Section` s and write it with :meth:`HtmlReport.write`. The file opens
in any browser without network access or other files (links to other local
reports excepted). Every text is HTML-escaped; numbers go through :func:`fmt`.

The one writer of rockpipe's HTML pages: the main job's report
(:mod:`rockpipe.report.main_job`), the validation reports
(:mod:`rockpipe.validation.report`) and the diagnosis report
(:mod:`rockpipe.diagnose.report`). Figures come from PNG files
(:class:`Figure`), PNG bytes (:meth:`Figure.from_png`) or matplotlib figures
(:func:`figure_png`); tables from rows of values or from a list of dicts
(:meth:`Table.from_records`).
"""

from __future__ import annotations

import base64
import html
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 1100px;
       margin: 2em auto; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { border-bottom: 1px solid #bbb; margin-top: 2em; }
.subtitle { color: #555; margin-top: -.6em; }
.summary { background: #f3f6fa; border: 1px solid #c9d6e6; padding: .6em 1.2em; border-radius: 4px; }
.summary h2 { margin-top: .3em; }
nav ol { margin-top: 1em; }
.note { background: #fff6e0; border-left: 4px solid #e0a800; padding: .4em .8em; margin: .8em 0; }
.note.bad { background: #fdecec; border-left-color: #c0392b; }
table { border-collapse: collapse; margin: .8em 0; font-size: 92%; }
.table-wrap { overflow-x: auto; max-width: 100%; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; }
th { background: #eee; }
th.num, td.num { text-align: right; font-variant-numeric: tabular-nums; }
td.num { white-space: nowrap; }
table.kv td:first-child { font-weight: 600; background: #fafafa; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { color: #444; font-size: 90%; }
caption { caption-side: top; text-align: left; color: #444; font-size: 95%; padding-bottom: .3em; }
code { background: #f4f4f4; padding: 0 .2em; }
.footer { color: #666; font-size: 80%; margin-top: 2em; }
"""


def fmt(value, digits: int = 3, unit: str = "") -> str:
    """A number with ``digits`` significant digits (plus ``unit``), ``-`` for None/NaN; other values as text."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        text = f"{value:,}"
    elif isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        text = f"{value:.{digits}g}"
        if "e" in text and 1e-3 <= abs(value) < 1e7:   # keep plain notation for moderate numbers
            text = f"{value:.{max(digits - 1 - int(math.floor(math.log10(abs(value)))), 0)}f}"
    elif isinstance(value, dict):               # e.g. one number per component: "x 0.12, y 0.3"
        return ", ".join(f"{k} {fmt(v, digits)}" for k, v in value.items())
    else:
        return str(value)
    return f"{text} {unit}".rstrip() if unit else text


def png_data_uri(path: str | Path) -> str:
    """``data:image/png;base64,...`` of a PNG file (InputError if it is missing or not a PNG)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("figure", str(path), "an existing PNG file")
    return png_bytes_data_uri(path.read_bytes(), str(path))


def png_bytes_data_uri(data: bytes, source: str = "PNG bytes") -> str:
    """``data:image/png;base64,...`` of PNG bytes (InputError naming ``source`` if they are not a PNG)."""
    if not bytes(data).startswith(PNG_SIGNATURE):
        raise InputError("figure", source, "a PNG file (the file does not start with the PNG signature)")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def figure_png(fig, dpi: int = 90) -> bytes:
    """A matplotlib figure rendered to PNG bytes (tight bounding box), then closed.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure; closed afterwards so that a long run does not keep figures open.
    dpi : int
        Resolution [dots per inch].
    """
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _e(text) -> str:
    return html.escape(str(text), quote=True)


@dataclass
class Paragraph:
    """A paragraph of plain text (escaped)."""

    text: str

    def html(self) -> str:
        return f"<p>{_e(self.text)}</p>"


@dataclass
class Note:
    """A highlighted remark; ``bad=True`` for a warning that changes how results read."""

    text: str
    bad: bool = False

    def html(self) -> str:
        return f'<div class="note{" bad" if self.bad else ""}">{_e(self.text)}</div>'


@dataclass
class Link:
    """A link to another file (relative to the report), with a short text."""

    href: str
    text: str

    def html(self) -> str:
        return f'<p><a href="{_e(self.href)}">{_e(self.text)}</a></p>'


@dataclass
class BulletList:
    """An unordered list of plain texts (escaped)."""

    items: list

    def html(self) -> str:
        return "<ul>" + "".join(f"<li>{_e(t)}</li>" for t in self.items) + "</ul>"


@dataclass
class KeyValues:
    """A two-column table of labelled values (values formatted with :func:`fmt`)."""

    items: list                      # [(label, value)] or [(label, value, unit)]
    caption: str = ""

    def html(self) -> str:
        rows = []
        for item in self.items:
            label, value, unit = (*item, "")[:3] if len(item) == 2 else item
            rows.append(f"<tr><td>{_e(label)}</td><td>{_e(fmt(value, unit=unit))}</td></tr>")
        cap = f"<caption>{_e(self.caption)}</caption>" if self.caption else ""
        return f'<table class="kv">{cap}{"".join(rows)}</table>'


@dataclass
class Table:
    """A table: ``columns`` (header texts) and ``rows`` (lists of values, formatted with :func:`fmt`)."""

    columns: list
    rows: list
    caption: str = ""
    digits: int = 3

    def __post_init__(self):
        for k, row in enumerate(self.rows):
            if len(row) != len(self.columns):
                raise InputError(f"rows[{k}]", len(row), f"{len(self.columns)} values (one per column)")

    @classmethod
    def from_frame(cls, frame, caption: str = "", index: bool = True, digits: int = 3) -> "Table":
        """From a pandas DataFrame (the index as the first column when ``index``)."""
        cols = ([frame.index.name or ""] if index else []) + [str(c) for c in frame.columns]
        rows = [([idx] if index else []) + list(vals) for idx, vals in zip(frame.index, frame.itertuples(index=False))]
        return cls(cols, [[_py(v) for v in r] for r in rows], caption, digits)

    @classmethod
    def from_records(cls, records: list, columns: list | None = None, caption: str = "",
                     digits: int = 3) -> "Table":
        """From a list of dicts, one per row; a key a row lacks is an empty (``-``) cell.

        ``columns`` default: every key of the rows, in the order they first appear.
        """
        if columns is None:
            columns = list(dict.fromkeys(k for row in records for k in row))
        return cls([str(c) for c in columns], [[_py(row.get(c)) for c in columns] for row in records],
                   caption, digits)

    def html(self) -> str:
        # a column of numbers (and empty cells) is right-aligned, so its digits line up; text reads
        # from the left
        num = [any(_is_number(r[j]) for r in self.rows) and all(_is_number(r[j]) or r[j] is None for r in self.rows)
               for j in range(len(self.columns))]
        cls = [' class="num"' if n else "" for n in num]
        head = "".join(f"<th{k}>{_e(c)}</th>" for c, k in zip(self.columns, cls))
        body = "".join("<tr>" + "".join(f"<td{k}>{_e(fmt(v, self.digits))}</td>" for v, k in zip(row, cls))
                       + "</tr>" for row in self.rows)
        cap = f"<caption>{_e(self.caption)}</caption>" if self.caption else ""
        # a table wider than the page scrolls inside it instead of spilling over the margin
        return (f'<div class="table-wrap"><table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'
                "</div>")


def _py(v):
    """numpy scalars -> Python scalars (for fmt)."""
    return v.item() if hasattr(v, "item") else v


def _is_number(v) -> bool:
    """A number, or a bound written as text (``"< 1e-300"``): a cell of a right-aligned column."""
    if isinstance(v, str):
        return re.fullmatch(r"[<>]=? ?[-+]?[0-9.]+(e[-+]?[0-9]+)?", v.strip()) is not None
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def slug(title: str) -> str:
    """An HTML id from a section title: lower case, runs of other characters as one ``-``.

    >>> slug("Fit before and after (PSIS-LOO)")
    'fit-before-and-after-psis-loo'
    """
    return re.sub(r"[^a-z0-9]+", "-", str(title).lower()).strip("-") or "section"


@dataclass
class Figure:
    """A PNG figure, embedded as base64: a file (read when the report is rendered) or PNG bytes.

    Attributes
    ----------
    path : path or None
        The PNG file; None with ``png``.
    caption : str
        Shown under the figure (none when empty).
    png : bytes, optional
        The PNG itself (:meth:`from_png`), used instead of ``path``.
    alt : str
        Alternative text; default the caption, else the file name.
    """

    path: Path | None
    caption: str = ""
    png: bytes | None = None
    alt: str = ""

    @classmethod
    def from_png(cls, data: bytes, caption: str = "", alt: str = "") -> "Figure":
        """A figure from PNG bytes (e.g. :func:`figure_png` of a matplotlib figure)."""
        return cls(None, caption, png=bytes(data), alt=alt)

    def html(self) -> str:
        cap = f"<figcaption>{_e(self.caption)}</figcaption>" if self.caption else ""
        src = png_bytes_data_uri(self.png) if self.png is not None else png_data_uri(self.path)
        alt = self.alt or self.caption or (Path(self.path).name if self.path is not None else "figure")
        return f'<figure><img alt="{_e(alt)}" src="{src}">{cap}</figure>'


@dataclass
class Section:
    """A titled section: a list of blocks rendered in order.

    ``anchor``: its HTML id, the target of the report's table of contents; default :func:`slug` of the
    title.
    """

    title: str
    blocks: list = field(default_factory=list)
    anchor: str = ""

    def __post_init__(self):
        self.anchor = self.anchor or slug(self.title)

    def html(self, anchor: str | None = None) -> str:
        """The section; ``anchor`` replaces its id (the report's, unique among its sections)."""
        return (f'<section id="{_e(anchor or self.anchor)}"><h2>{_e(self.title)}</h2>'
                + "".join(b.html() for b in self.blocks) + "</section>")


@dataclass
class HtmlReport:
    """A report: a title, a summary box (blocks) and sections.

    Examples
    --------
    >>> r = HtmlReport("Demo", summary=[Paragraph("ok")], sections=[Section("A", [KeyValues([("x", 1.5, "m")])])])
    >>> "<td>1.5 m</td>" in r.render()
    True
    """

    title: str
    subtitle: str = ""
    summary: list = field(default_factory=list)
    sections: list = field(default_factory=list)
    footer: list = field(default_factory=list)        # blocks after the sections (seed, set-up)

    def render(self) -> str:
        """The HTML document (str)."""
        sub = f'<p class="subtitle">{_e(self.subtitle)}</p>' if self.subtitle else ""
        summary = ('<div class="summary"><h2>Summary</h2>' + "".join(b.html() for b in self.summary) + "</div>"
                   if self.summary else "")
        # two sections of one title get ids -2, -3... (a link must lead to its own section)
        ids = []
        for sec in self.sections:
            anchor, k = sec.anchor, 2
            while anchor in ids:
                anchor, k = f"{sec.anchor}-{k}", k + 1
            ids.append(anchor)
        toc = ("<nav><ol>" + "".join(f'<li><a href="#{_e(a)}">{_e(s.title)}</a></li>' for s, a in zip(self.sections, ids))
               + "</ol></nav>") if self.sections else ""
        body = "".join(s.html(a) for s, a in zip(self.sections, ids))
        if self.footer:
            body += '<footer class="footer">' + "".join(b.html() for b in self.footer) + "</footer>"
        return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
                f'<meta name="viewport" content="width=device-width, initial-scale=1">'
                f"<title>{_e(self.title)}</title><style>{CSS}</style></head><body>"
                f"<h1>{_e(self.title)}</h1>{sub}{summary}{toc}{body}</body></html>\n")

    def write(self, path: str | Path) -> Path:
        """Render and write atomically (a reader never sees a partial file)."""
        import os
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(self.render(), encoding="utf-8")
        os.replace(tmp, path)
        return path
