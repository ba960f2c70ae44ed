"""The report document: :class:`Report`, its blocks rendered to Markdown and to self-contained HTML."""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path

# ---------------------------------------------------------------------------------------
# The report document
# ---------------------------------------------------------------------------------------


@dataclass
class Report:
    """Report content as blocks, rendered to Markdown and to self-contained HTML.

    With ``numbered``, level-1 headings are numbered in order (``3. Validation``) unless
    added with ``number=False``.
    """

    title: str
    blocks: list = field(default_factory=list)
    numbered: bool = False
    sections: int = 0

    def h(self, level: int, text: str, number: bool = True):
        if level == 1 and self.numbered and number:
            self.sections += 1
            text = f"{self.sections}. {text}"
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def note(self, text: str):
        self.blocks.append(("note", text))

    def table(self, headers, rows, caption: str = ""):
        self.blocks.append(("table", list(headers), [list(map(_cell, r)) for r in rows], caption))

    def figure(self, path: Path, caption: str):
        self.blocks.append(("figure", Path(path), caption))

    def markdown(self, base: Path) -> str:
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            out += _markdown_block(b, base)
        return "\n".join(out)

    def html(self) -> str:
        out = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">",
               f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head><body>",
               f"<h1>{html.escape(self.title)}</h1>"]
        for b in self.blocks:
            out += _html_block(b)
        out.append("</body></html>")
        return "\n".join(out)


_CSS = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
        ".scroll{overflow-x:auto;max-width:100%;margin:0.5em 0 1.5em}table{border-collapse:collapse}"
        "td,th{border:1px solid #bbb;padding:3px 8px;"
        "text-align:right}th{background:#eee}td:first-child{text-align:left}img{max-width:100%}"
        "blockquote{border-left:4px solid #e0a000;margin:0;padding:0.3em 1em;background:#fff8e6}"
        "figcaption{font-style:italic;color:#555;margin-bottom:1.5em}caption{font-style:italic;text-align:left}")


def _markdown_block(b: tuple, base: Path) -> list[str]:
    kind = b[0]
    if kind == "h":
        return ["#" * (b[1] + 1) + " " + b[2], ""]
    if kind == "p":
        return [b[1], ""]
    if kind == "note":
        return ["> " + b[1], ""]
    if kind == "table":
        _, headers, rows, caption = b
        return (([f"*{caption}*", ""] if caption else []) + ["| " + " | ".join(headers) + " |",
                                                              "|" + "---|" * len(headers)]
                + ["| " + " | ".join(r) + " |" for r in rows] + [""])
    return [f"![{b[2]}]({b[1].relative_to(base).as_posix()})", "", f"*{b[2]}*", ""]


def _html_block(b: tuple) -> list[str]:
    kind = b[0]
    if kind == "h":
        return [f"<h{b[1] + 1}>{html.escape(b[2])}</h{b[1] + 1}>"]
    if kind == "p":
        return [f"<p>{html.escape(b[1])}</p>"]
    if kind == "note":
        return [f"<blockquote>{html.escape(b[1])}</blockquote>"]
    if kind == "table":
        _, headers, rows, caption = b
        return (["<div class=\"scroll\"><table>" + (f"<caption>{html.escape(caption)}</caption>" if caption else ""),
                 "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in headers) + "</tr>"]
                + ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows]
                + ["</table></div>"])
    data = base64.b64encode(b[1].read_bytes()).decode("ascii")
    return [f"<figure><img alt=\"{html.escape(b[2])}\" src=\"data:image/png;base64,{data}\">"
            f"<figcaption>{html.escape(b[2])}</figcaption></figure>"]


def _cell(v) -> str:
    """A table cell as shown (and written to the report's CSV files): floats to 4 digits, ``-`` when undefined."""
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4g}"
    return str(v)
