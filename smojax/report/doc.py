"""The report as a document: a list of blocks (`Doc`), rendered to Markdown (`render_md`, report.md)
and to self-contained HTML (`render_html`, report.html: figures embedded as base64 data URIs,
inline `CSS`), so that it opens in a browser with no server."""
from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from smojax.study.analysis import fmt

@dataclass
class Doc:
    """A report as a list of blocks, rendered both to Markdown and to self-contained HTML."""
    blocks: list = field(default_factory=list)

    def h(self, level, text):
        self.blocks.append(("h", level, text))

    def p(self, text):
        self.blocks.append(("p", text))

    def warn(self, text):
        self.blocks.append(("warn", text))

    def answer(self, text):
        """The headline: what the study found, first."""
        self.blocks.append(("answer", text))

    def items(self, rows):
        if rows:
            self.blocks.append(("ul", list(rows)))

    def table(self, df: pd.DataFrame, caption=""):
        self.blocks.append(("table", df, caption))

    def fig(self, name, caption):
        self.blocks.append(("fig", name, caption))

    def details(self, summary):
        """Open a collapsible block (the set-up, below the findings); `end_details` closes it."""
        self.blocks.append(("details", summary))

    def end_details(self):
        self.blocks.append(("/details",))

    def figures(self):
        return [b[1] for b in self.blocks if b[0] == "fig"]


def _md_cell(v) -> str:
    s = fmt(v) if isinstance(v, (float, np.floating)) else str(v)
    return s.replace("|", "\\|").replace("\n", " ")


def render_md(doc: Doc) -> str:
    out = []
    for b in doc.blocks:
        kind = b[0]
        if kind == "h":
            out.append("#" * b[1] + " " + b[2])
        elif kind == "p":
            out.append(b[1])
        elif kind == "warn":
            out.append("> **Note.** " + b[1])
        elif kind == "answer":
            out.append("> " + b[1])
        elif kind == "ul":
            out.append("\n".join(f"- {r}" for r in b[1]))
        elif kind == "table":
            df, cap = b[1], b[2]
            lines = ["| " + " | ".join(_md_cell(c) for c in df.columns) + " |",
                     "|" + "---|" * len(df.columns)]
            lines += ["| " + " | ".join(_md_cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
            out.append((f"*{cap}*\n\n" if cap else "") + "\n".join(lines))
        elif kind == "fig":
            out.append(f"![{Path(b[1]).stem}]({b[1]})\n\n*{b[2]}*")
        elif kind == "details":  # GitHub renders Markdown inside <details> after a blank line
            out.append(f"<details><summary>{html.escape(b[1])}</summary>")
        elif kind == "/details":
            out.append("</details>")
    return "\n\n".join(out) + "\n"


CSS = """body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;max-width:60rem;margin:2rem auto;
padding:0 1rem;color:#222;line-height:1.45}h1{font-size:1.5rem}h2{font-size:1.2rem;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.8rem;margin:.5rem 0;display:block;max-width:100%;overflow-x:auto}td,th{border:1px solid #ccc;padding:.2rem .5rem;
text-align:left}th{background:#f3f3f3}figure{margin:1rem 0}img{max-width:100%}figcaption{font-size:.85rem;
color:#444}.note{background:#fff4d6;border-left:4px solid #e0a800;padding:.4rem .8rem}caption{text-align:left;
font-style:italic;font-size:.85rem}.answer{font-size:1.05rem;background:#eef6ee;border-left:4px solid #3a7d3a;
padding:.5rem .8rem}details{margin:1rem 0}summary{cursor:pointer;font-weight:600}"""


def _inline(text: str) -> str:
    """Escape, then the two bits of Markdown the report uses inline: **bold** and `code`."""
    s = html.escape(text)
    s = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", s)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", s)


def render_html(doc: Doc, folder: Path, title: str) -> str:
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"]
    for b in doc.blocks:
        kind = b[0]
        if kind == "h":
            out.append(f"<h{b[1]}>{_inline(b[2])}</h{b[1]}>")
        elif kind == "p":
            out.append(f"<p>{_inline(b[1])}</p>")
        elif kind == "warn":
            out.append(f'<p class="note"><b>Note.</b> {_inline(b[1])}</p>')
        elif kind == "ul":
            out.append("<ul>" + "".join(f"<li>{_inline(r)}</li>" for r in b[1]) + "</ul>")
        elif kind == "table":
            df, cap = b[1], b[2]
            rows = ["<table>" + (f"<caption>{_inline(cap)}</caption>" if cap else ""),
                    "<tr>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns) + "</tr>"]
            rows += ["<tr>" + "".join(f"<td>{html.escape(_md_cell(v).replace(chr(92) + '|', '|'))}</td>"
                                      for v in row) + "</tr>" for row in df.itertuples(index=False)]
            out.append("\n".join(rows) + "</table>")
        elif kind == "answer":
            out.append(f'<p class="answer">{_inline(b[1])}</p>')
        elif kind == "details":
            out.append(f"<details><summary>{html.escape(b[1])}</summary>")
        elif kind == "/details":
            out.append("</details>")
        elif kind == "fig":
            data = base64.b64encode((folder / b[1]).read_bytes()).decode("ascii")
            cap = _inline(b[2])
            out.append(f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(b[2])}">'
                       f"<figcaption>{cap}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
