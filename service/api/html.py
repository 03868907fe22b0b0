"""The server-rendered pages' shell: one stylesheet, escaped titles, plain HTML without a front-end build."""
from __future__ import annotations

from html import escape

from fastapi.responses import HTMLResponse

STYLE = ("body{font-family:system-ui,sans-serif;margin:2rem;max-width:72rem;color:#222}"
         "table{border-collapse:collapse;margin:.5rem 0 1rem}td,th{padding:.25rem .7rem;border-bottom:1px solid #ddd;"
         "text-align:right}th{background:#f4f4f4}td.l,th.l{text-align:left}tr.perfect,tr.identity{color:#666;"
         "font-style:italic}.warn{background:#fff4e5;border-left:4px solid #f0a020;padding:.4rem .8rem;margin:.4rem 0}"
         "nav a{margin-right:1rem}img{max-width:100%}code{background:#f4f4f4;padding:0 .2rem}")
NAV = "<nav><a href='/'>PhysReg Bench</a><a href='/docs'>API docs</a></nav>"


def page(title: str, body: str, status_code: int = 200) -> HTMLResponse:
    """A whole HTML document around ``body`` (already escaped by the caller)."""
    return HTMLResponse(f"<!doctype html><html lang='en'><head><meta charset='utf-8'>"
                        f"<meta name='viewport' content='width=device-width,initial-scale=1'>"
                        f"<title>{escape(title)}</title><style>{STYLE}</style></head>"
                        f"<body>{NAV}{body}</body></html>", status_code=status_code)


def table(head: list[str], rows: list[list[str]], left: int = 1) -> str:
    """An HTML table; cells are already escaped; the first ``left`` columns are left-aligned."""
    def cls(i: int) -> str:
        return " class='l'" if i < left else ""

    h = "".join(f"<th{cls(i)}>{c}</th>" for i, c in enumerate(head))
    b = "".join("<tr>" + "".join(f"<td{cls(i)}>{c}</td>" for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{b}</table>"
