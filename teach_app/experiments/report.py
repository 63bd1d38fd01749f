"""A short HTML report of an experiment (XHTML: it parses as XML), next to its SVG figures."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from xml.sax.saxutils import escape


def write_report(path: str | Path, title: str, paragraphs: Sequence[str], tables: Sequence[tuple[str, str]],
                 figures: Sequence[tuple[str, str]], results: dict) -> Path:
    """Write ``path``: ``paragraphs`` (plain text), ``tables`` (caption, preformatted text),
    ``figures`` (caption, SVG file name relative to the report) and ``results`` as JSON."""
    body = [f"<h1>{escape(title)}</h1>"]
    body += [f"<p>{escape(p)}</p>" for p in paragraphs]
    for caption, text in tables:
        body.append(f"<h2>{escape(caption)}</h2><pre>{escape(text)}</pre>")
    for caption, name in figures:
        body.append(f'<figure><img src="{escape(name)}" alt="{escape(caption)}"/>'
                    f"<figcaption>{escape(caption)}</figcaption></figure>")
    body.append("<h2>results.json</h2><details><summary>all numbers</summary><pre>"
                + escape(json.dumps(results, indent=1)) + "</pre></details>")
    html = ('<?xml version="1.0" encoding="utf-8"?>\n<!DOCTYPE html>\n'
            '<html xmlns="http://www.w3.org/1999/xhtml" lang="en"><head><meta charset="utf-8"/>'
            f"<title>{escape(title)}</title><style>body{{font-family:sans-serif;max-width:70em;margin:1em auto}}"
            "pre{background:#f4f4f4;padding:.5em;overflow-x:auto}img{max-width:100%}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
    path = Path(path)
    path.write_text(html, encoding="utf-8")
    return path
