"""`smojax report DIR`: the report of a results folder, as report.md + report.html.

`make_report(out_dir)` reads what the folder holds, draws the figures as PNG beside the report,
and writes
- `report.md`: the study (system, what was varied, samples, seed, versions, timings), then the
  findings (tables, figures with captions), the figures linked as files beside it;
- `report.html`: the same, self-contained (figures embedded as base64 data URIs, inline CSS), so it
  opens in a browser with no server;
- `best_settings.csv` (sweeps): the best-setting table (`analysis.best_settings`).

The renderer is chosen by the kind the folder records (its marker, else its meta.json) from
`REPORTS`, a registry of `Renderer`s; a kind with no renderer is refused, so a report never replaces
another kind's. One job per module: `doc` (the document and its Markdown/HTML), `folder` (reading a
results folder and describing its study), `run`, `sweep`, `compare`, `tune` (one kind each).
A report on an incomplete folder says what is missing and draws what it can.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from smojax import __version__
from smojax.engine.store import claim, write_text
from smojax.registry import Registry
from smojax.report import plots
from smojax.report.doc import Doc, render_html, render_md
from smojax.report.folder import Folder, read_folder


@dataclass(frozen=True)
class Renderer:
    """The report of one kind of results folder: `draw(folder, dpi, chatter_limit) -> (Doc, title)`
    draws the figures into the folder; `tables` are the files it writes beside the report."""
    name: str  # the folder kind, as its marker records it
    draw: Callable[[Folder, int, float | None], tuple[Doc, str]]
    tables: tuple[str, ...] = ()


# Each kind's module is imported when its report is drawn: a run's report (at the end of every
# `smojax run`) does not import the sweep's, comparison's, tuning's and worst case's (0.1 s).
def _run(f, dpi, _limit):
    from smojax.report.run import run_report

    return run_report(f, dpi)


def _sweep(f, dpi, limit):
    from smojax.report.sweep import sweep_report

    return sweep_report(f, dpi, limit)


def _compare(f, dpi, limit):
    from smojax.report.compare import compare_report

    return compare_report(f, dpi, limit)


def _tune(f, dpi, limit):
    from smojax.report.tune import tune_report

    return tune_report(f, dpi, limit)


def _worst(f, dpi, limit):
    from smojax.report.worst import worst_report

    return worst_report(f, dpi, limit)


REPORTS = Registry("results-folder kind")
REPORTS.register(Renderer("run", _run))
REPORTS.register(Renderer("sweep", _sweep, tables=("best_settings.csv",)))
REPORTS.register(Renderer("compare", _compare))
REPORTS.register(Renderer("tune", _tune))
REPORTS.register(Renderer("worst", _worst))


def make_report(out_dir, *, chatter_limit: float | None = None, dpi: int = plots.DPI) -> Path:
    """Draw the report of a results folder; returns the path of report.html.

    out_dir: a folder written by `smojax run`, `sweep` (a comparison too) or `tune`, complete or not.
    chatter_limit: the best-setting table's limit on median chatter_tv [1/s] (default: the config's
    `sweep.chatter_limit`, else `default_chatter_limit`, the median over the grid).
    Raises FileNotFoundError (no such folder, or a folder with none of the results files),
    ValueError (a file, not a folder; a kind with no renderer; a folder whose tables cannot be read).
    """
    f = read_folder(out_dir)
    if f.kind not in REPORTS:
        raise ValueError(f"{f.path} is a results folder of kind {f.kind!r}, which has no report (known kinds: "
                         f"{', '.join(REPORTS.names())}); nothing was written")
    renderer = REPORTS[f.kind]
    doc, title = renderer.draw(f, dpi, chatter_limit)
    doc.p(f"Drawn by `smojax report` (smojax {__version__}) from the files of this folder.")
    written = ["report.md", "report.html", *doc.figures(), *f.written,
               *(t for t in renderer.tables if (f.path / t).is_file())]
    claim(f.path, f.kind, written)  # before the report files: the folder stays recognisable
    write_text(f.path / "report.md", render_md(doc))
    out = f.path / "report.html"
    write_text(out, render_html(doc, f.path, title))
    return out
