"""Reports: a self-contained HTML writer (:mod:`.html`), the report's figures (:mod:`.figures`), hazard
numbers of a trajectory run (:mod:`.hazard`) and the main job's report (:mod:`.main_job`)."""

from .html import Figure, HtmlReport, KeyValues, Link, Note, Paragraph, Section, Table, fmt, png_data_uri

__all__ = ["Figure", "HtmlReport", "KeyValues", "Link", "Note", "Paragraph", "Section", "Table", "fmt",
           "png_data_uri"]
