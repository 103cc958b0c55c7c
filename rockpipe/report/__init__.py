"""Reports: a self-contained HTML writer (:mod:`.html`), the report's figures (:mod:`.figures`), hazard
numbers of a trajectory run (:mod:`.hazard`) and the main job's report (:mod:`.main_job`)."""

# the HTML blocks and helpers are re-exported so that report writers import them from one place
from .html import (BulletList, Figure, HtmlReport, KeyValues, Link, Note, Paragraph, Section, Table, figure_png, fmt,
                   png_data_uri)

__all__ = ["BulletList", "Figure", "HtmlReport", "KeyValues", "Link", "Note", "Paragraph", "Section", "Table",
           "figure_png", "fmt", "png_data_uri"]
