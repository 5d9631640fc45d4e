"""A small report writer: the same content as one self-contained HTML page and as Markdown.

Content is a list of blocks (headings, paragraphs, tables, images). HTML embeds every image as a
base64 data URI so the page can be mailed or archived as one file; Markdown links the PNGs,
which are written beside it.

>>> r = Report("Demo")
>>> r.table(["class", "IoU"], [["road", 0.9]])
>>> "<td>0.900</td>" in r.html()
True
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import numpy as np

from toolkit.io.atomic import write_text_atomic

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1240px;margin:2em auto;padding:0 1em;color:#222}
h1{border-bottom:2px solid #444}h2{margin-top:1.8em;border-bottom:1px solid #bbb}
.tw{overflow-x:auto;max-width:100%;margin:0.8em 0}.tw table{margin:0}
table{border-collapse:collapse;margin:0.8em 0;font-size:0.92em}
.tw td:first-child,.tw th:first-child{position:sticky;left:0;background:#fff}.tw th:first-child{background:#f0f0f0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}
figure{display:inline-block;margin:0.5em;vertical-align:top;max-width:100%}img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:0.85em;color:#555}code,pre{background:#f6f6f6;padding:1px 4px}
"""


def _cell(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "–" if not np.isfinite(value) else f"{value:.3f}"
    return str(value)


def _shift_headings(text: str, shift: int) -> str:
    return "\n".join(("#" * shift + line) if line.startswith("#") else line for line in text.splitlines())


def _inline(text: str) -> str:
    out = html.escape(text)
    out = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", out)
    out = re.sub(r"`(.+?)`", r"<code>\1</code>", out)
    return out


def markdown_to_html(text: str) -> str:
    """The Markdown our stages write — headings, pipe tables, paragraphs, lists, bold, code — as HTML."""
    parts, para, rows = [], [], []

    def flush():
        if para:
            parts.append("<p>" + _inline(" ".join(para)) + "</p>")
            para.clear()
        if rows:
            body = [r for r in rows if not re.fullmatch(r"\|?[\s:|-]+\|?", r)]
            cells = [[c.strip() for c in r.strip().strip("|").split("|")] for r in body]
            head = "".join(f"<th>{_inline(c)}</th>" for c in cells[0])
            rest = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>" for row in cells[1:])
            parts.append(f"<div class='tw'><table><tr>{head}</tr>{rest}</table></div>")
            rows.clear()

    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("|"):
            if para:
                flush()
            rows.append(stripped)
            continue
        if rows:
            flush()
        if not stripped:
            flush()
        elif stripped.startswith("#"):
            flush()
            level = min(6, len(stripped) - len(stripped.lstrip("#")))
            parts.append(f"<h{level}>{_inline(stripped.lstrip('#').strip())}</h{level}>")
        elif stripped.startswith(("- ", "* ")):
            flush()
            parts.append(f"<ul><li>{_inline(stripped[2:])}</li></ul>")
        else:
            para.append(stripped)
    flush()
    return "\n".join(parts)


class Report:
    def __init__(self, title: str):
        self.title = title
        self.blocks: list[tuple] = []

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(("h", level, text))

    def paragraph(self, text: str) -> None:
        self.blocks.append(("p", text))

    def code(self, text: str) -> None:
        self.blocks.append(("code", text))

    def markdown_text(self, text: str, shift: int = 1) -> None:
        """A Markdown fragment written by a stage (headings shifted down ``shift`` levels)."""
        self.blocks.append(("md", text, shift))

    def table(self, header, rows) -> None:
        self.blocks.append(("table", list(header), [list(r) for r in rows]))

    def html_block(self, fragment: str, markdown: str, head=()) -> None:
        """Raw HTML (an interactive view) and what Markdown says in its place; ``head``:
        ``(key, html)`` parts the page needs once in its <head> (scripts, styles), embedded
        once however many blocks ask for the same key."""
        self.blocks.append(("html", fragment, markdown, tuple(head)))

    def image(self, path, caption: str = "") -> None:
        """Add a PNG by path (it must exist when the report is written)."""
        self.blocks.append(("img", Path(path), caption))

    # -- output -----------------------------------------------------------------------------------
    def markdown(self, relative_to: Path | None = None) -> str:
        """Markdown text; image links relative to ``relative_to`` where possible."""
        return "\n".join(self._lines(relative_to)) + "\n"

    def _lines(self, relative_to):
        lines = [f"# {self.title}", ""]
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                lines += ["#" * block[1] + " " + block[2], ""]
            elif kind == "p":
                lines += [block[1], ""]
            elif kind == "code":
                lines += ["```", block[1], "```", ""]
            elif kind == "md":
                lines += [_shift_headings(block[1], block[2]), ""]
            elif kind == "table":
                header, rows = block[1], block[2]
                lines.append("| " + " | ".join(map(str, header)) + " |")
                lines.append("|" + "|".join("---" for _ in header) + "|")
                lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in rows]
                lines.append("")
            elif kind == "html":
                lines += [block[2], ""]
            elif kind == "img":
                path = block[1]
                rel = path.relative_to(relative_to) if relative_to and path.is_relative_to(relative_to) else path
                lines += [f"![{block[2]}]({rel.as_posix()})", f"*{block[2]}*" if block[2] else "", ""]
        return lines

    def html(self) -> str:
        once: dict[str, str] = {}
        for block in self.blocks:
            if block[0] == "html":
                for key, text in block[3]:
                    once.setdefault(key, text)
        parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}</title>"
                 f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
                 f"<style>{_CSS}</style>{''.join(once.values())}</head><body><h1>{html.escape(self.title)}</h1>"]
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                parts.append(f"<h{block[1]}>{html.escape(block[2])}</h{block[1]}>")
            elif kind == "p":
                parts.append(f"<p>{html.escape(block[1])}</p>")
            elif kind == "code":
                parts.append(f"<pre>{html.escape(block[1])}</pre>")
            elif kind == "md":
                parts.append(markdown_to_html(_shift_headings(block[1], block[2])))
            elif kind == "table":
                head = "".join(f"<th>{html.escape(str(h))}</th>" for h in block[1])
                body = "".join("<tr>" + "".join(f"<td>{html.escape(_cell(v))}</td>" for v in row) + "</tr>"
                               for row in block[2])
                parts.append(f"<div class='tw'><table><tr>{head}</tr>{body}</table></div>")
            elif kind == "html":
                parts.append(block[1])
            elif kind == "img":
                data = base64.b64encode(Path(block[1]).read_bytes()).decode("ascii")
                parts.append(f"<figure><img src='data:image/png;base64,{data}' alt='{html.escape(block[2])}'>"
                             f"<figcaption>{html.escape(block[2])}</figcaption></figure>")
        parts.append("</body></html>")
        return "\n".join(parts)

    def write(self, out_dir, stem: str = "report") -> tuple[Path, Path]:
        out_dir = Path(out_dir)
        html_path, md_path = out_dir / f"{stem}.html", out_dir / f"{stem}.md"
        write_text_atomic(html_path, self.html())
        write_text_atomic(md_path, self.markdown(out_dir))
        return html_path, md_path
