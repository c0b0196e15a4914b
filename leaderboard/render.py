"""The leaderboard in one format: Markdown, LaTeX, CSV (:mod:`leaderboard.tables`) or HTML (:mod:`leaderboard.html`).

Apart from both so that neither imports the other back (html builds on tables).
"""

from __future__ import annotations

from typing import Any

from leaderboard.html import render_html
from leaderboard.results import Run
from leaderboard.tables import FORMATS, build_tables, per_scene_csv, to_latex, to_markdown
from panoscan.errors import PanoScanError, unknown_name

__all__ = ["render", "FORMATS"]


def render(runs: list[Run], fmt: str = "md", **html_options: Any) -> str:
    """The leaderboard in one format.

    ``md`` and ``latex``: every table; ``csv``: the per-scene table; ``html``: one self-contained page
    (options go to :func:`leaderboard.html.render_html`).

    Raises:
        UnknownNameError: unknown format.
        PanoScanError: no runs.
    """
    if fmt not in FORMATS:
        raise unknown_name("leaderboard format", fmt, FORMATS)
    if not runs:
        raise PanoScanError("no results to show")
    if fmt == "csv":
        return per_scene_csv(runs)
    if fmt == "html":
        return render_html(runs, **html_options)
    tables = build_tables(runs)
    return to_markdown(tables) if fmt == "md" else to_latex(tables)
