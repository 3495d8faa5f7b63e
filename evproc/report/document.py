"""A small document model written both as Markdown (`index.md`, figures beside it) and as one
self-contained HTML file (`index.html`, figures embedded as base64 PNG, no external resources)."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

_CSS = (
    "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;line-height:1.45;color:#222}"
    "table{border-collapse:collapse;margin:1em 0;font-size:.9em}th,td{border:1px solid #ccc;padding:.25em .6em}"
    "th{background:#f2f2f2}td{text-align:right}td:first-child{text-align:left}img{max-width:100%}"
    "figure{margin:1em 0}figcaption{font-size:.85em;color:#555}code,pre{background:#f6f6f6}"
)


@dataclass
class Document:
    """Blocks in order: ("h", level, text), ("p", text), ("table", header, rows), ("img", path, caption),
    ("pre", text). Image paths are relative to the document's folder."""

    title: str
    blocks: list[tuple] = field(default_factory=list)

    def heading(self, level: int, text: str) -> None:
        self.blocks.append(("h", level, text))

    def para(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
        self.blocks.append(("table", list(header), [list(r) for r in rows]))

    def image(self, rel_path: str, caption: str) -> None:
        self.blocks.append(("img", rel_path, caption))

    def pre(self, text: str) -> None:
        self.blocks.append(("pre", text))

    def to_markdown(self) -> str:
        out = [f"# {self.title}", ""]
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                out += [f"{'#' * (block[1] + 1)} {block[2]}", ""]
            elif kind == "p":
                out += [block[1], ""]
            elif kind == "table":
                header, rows = block[1], block[2]
                out.append("| " + " | ".join(map(str, header)) + " |")
                out.append("|" + "---|" * len(header))
                out += ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows]
                out.append("")
            elif kind == "img":
                out += [f"![{block[2]}]({block[1]})", "", f"*{block[2]}*", ""]
            elif kind == "pre":
                out += ["```", block[1].rstrip("\n"), "```", ""]
        return "\n".join(out)

    def to_html(self, folder: Path) -> str:
        """HTML with every image read from `folder` and embedded (opens offline, alone)."""
        esc = html.escape
        out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{esc(self.title)}</title>",
               f"<style>{_CSS}</style></head><body>", f"<h1>{esc(self.title)}</h1>"]  # fmt: skip
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                level = min(block[1] + 1, 6)
                out.append(f"<h{level}>{esc(block[2])}</h{level}>")
            elif kind == "p":
                out.append(f"<p>{esc(block[1])}</p>")
            elif kind == "table":
                head = "".join(f"<th>{esc(str(h))}</th>" for h in block[1])
                body = "".join("<tr>" + "".join(f"<td>{esc(_cell(c))}</td>" for c in r) + "</tr>" for r in block[2])
                out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
            elif kind == "img":
                data = base64.b64encode((folder / block[1]).read_bytes()).decode()
                out.append(f"<figure><img alt='{esc(block[2])}' src='data:image/png;base64,{data}'>"
                           f"<figcaption>{esc(block[2])}</figcaption></figure>")  # fmt: skip
            elif kind == "pre":
                out.append(f"<pre>{esc(block[1])}</pre>")
        out.append("</body></html>")
        return "\n".join(out)


def _cell(value: object) -> str:
    if isinstance(value, str) and value and value.lstrip("-+").replace(".", "", 1).replace("e-", "", 1).isdigit():
        value = int(value) if value.lstrip("-+").isdigit() else float(value)  # numbers read from CSV
    if isinstance(value, float):
        if value != value:  # NaN
            return "–"
        return f"{value:.3f}" if abs(value) < 1000 else f"{value:.0f}"
    return "–" if value is None else str(value)
