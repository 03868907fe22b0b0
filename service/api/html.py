"""The server-rendered pages' shell: one stylesheet, escaped titles, plain HTML without a front-end build.

A page's error is HTML for a browser (``Accept: text/html``) and the API's JSON error body for
every other client (:func:`html_errors`), with the same status either way.
"""
from __future__ import annotations

import functools
import inspect
from html import escape

from fastapi import Request
from fastapi.responses import HTMLResponse, JSONResponse

from .deps import ApiError
from .errors import error_body

STYLE = ("body{font-family:system-ui,sans-serif;margin:2rem;max-width:72rem;color:#222;line-height:1.45}"
         "table{border-collapse:collapse;margin:.5rem 0 1rem}td,th{padding:.25rem .7rem;border-bottom:1px solid #ddd;"
         "text-align:right}th{background:#f4f4f4}td.l,th.l{text-align:left}tr.perfect,tr.identity{color:#666;"
         "font-style:italic}.warn{background:#fff4e5;border-left:4px solid #f0a020;padding:.4rem .8rem;margin:.4rem 0}"
         "nav a{margin-right:1rem}img{max-width:100%}code{background:#f4f4f4;padding:0 .2rem}"
         "pre{background:#f6f6f6;padding:.6rem .8rem;overflow-x:auto;border-radius:4px}pre code{background:none;padding:0}"
         ".howto td,.howto th{text-align:left}"
         "tr.case-start td{border-top:2px solid #999}.muted{color:#666}")
NAV = ("<nav><a href='/'>PhysReg Bench</a><a href='/howto'>How to submit</a>"
       "<a href='/docs'>API docs</a></nav>")


def page(title: str, body: str, status_code: int = 200) -> HTMLResponse:
    """A whole HTML document around ``body`` (already escaped by the caller)."""
    return HTMLResponse(f"<!doctype html><html lang='en'><head><meta charset='utf-8'>"
                        f"<meta name='viewport' content='width=device-width,initial-scale=1'>"
                        f"<title>{escape(title)}</title><style>{STYLE}</style></head>"
                        f"<body>{NAV}{body}</body></html>", status_code=status_code)


def table(head: list[str], rows: list[list[str]], left: int = 1, css_class: str = "",
          row_classes: list[str] | None = None) -> str:
    """An HTML table; cells are already escaped; the first ``left`` columns are left-aligned."""
    def cls(i: int) -> str:
        return " class='l'" if i < left else ""

    h = "".join(f"<th{cls(i)}>{c}</th>" for i, c in enumerate(head))
    rc = row_classes or [""] * len(rows)
    b = "".join((f"<tr class='{k}'>" if k else "<tr>") + "".join(f"<td{cls(i)}>{c}</td>" for i, c in enumerate(r))
                + "</tr>" for r, k in zip(rows, rc))
    css = f" class='{css_class}'" if css_class else ""
    return f"<table{css}><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>"


def wants_html(request: Request) -> bool:
    """True when the client asks for HTML first (a browser), False for API clients (curl, httpx: ``*/*``)."""
    accept = request.headers.get("accept", "")
    return "text/html" in accept.split(",")[0] or accept.startswith("text/html")


def error_response(request: Request, exc: ApiError) -> HTMLResponse | JSONResponse:
    """The error of a page: an HTML page for a browser, the API's JSON error body otherwise."""
    if not wants_html(request):
        return JSONResponse(error_body(exc.code, exc.message, exc.hint), status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))
    hint = f"<p>{escape(exc.hint)}</p>" if exc.hint else ""
    return page(f"{exc.status_code} {exc.code}", f"<h1>{exc.status_code}: {escape(exc.message)}</h1>{hint}"
                f"<p class='muted'>code <code>{escape(exc.code)}</code> · <a href='/'>home</a></p>",
                status_code=exc.status_code)


def html_errors(route):
    """Decorate a sync page route taking ``request: Request``: its ApiError becomes :func:`error_response`."""
    @functools.wraps(route)
    def wrapper(*args, **kwargs):
        try:
            return route(*args, **kwargs)
        except ApiError as exc:
            return error_response(kwargs["request"], exc)

    wrapper.__signature__ = inspect.signature(route)
    return wrapper
