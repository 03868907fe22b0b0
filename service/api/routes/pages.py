"""Minimal HTML pages: the suite index and a leaderboard table (the JSON API is the real interface)."""
from __future__ import annotations

from html import escape
from urllib.parse import urlencode

from fastapi import APIRouter, Query
from fastapi.responses import HTMLResponse
from sqlalchemy import select
from sqlalchemy.orm import selectinload

from ... import leaderboard as lb
from ...models import Suite
from ..deps import ApiError, SessionDep

router = APIRouter(tags=["pages"], include_in_schema=False)

STYLE = ("body{font-family:system-ui,sans-serif;margin:2rem;max-width:70rem}table{border-collapse:collapse}"
         "td,th{padding:.3rem .8rem;border-bottom:1px solid #ddd;text-align:right}td:nth-child(2),th:nth-child(2),"
         "td:nth-child(3),th:nth-child(3){text-align:left}tr.perfect{color:#666;font-style:italic}")


def _page(title: str, body: str) -> HTMLResponse:
    return HTMLResponse(f"<!doctype html><html><head><meta charset='utf-8'><title>{escape(title)}</title>"
                        f"<style>{STYLE}</style></head><body>{body}</body></html>")


def _runtime(v: float | None) -> str:
    return "" if v is None else f"{v:.1f}"


@router.get("/", response_class=HTMLResponse)
def index(session: SessionDep):
    items = "".join(
        f"<li><a href='/leaderboard/{escape(s.name)}'>{escape(s.name)}</a> — {len(s.cases)} case(s), "
        f"{escape(s.visibility)}</li>"
        for s in session.scalars(select(Suite).options(selectinload(Suite.cases)).order_by(Suite.name)))
    return _page("PhysReg Bench", "<h1>PhysReg Bench</h1><p>Registration accuracy against FEM ground truth. "
                 "API docs: <a href='/docs'>/docs</a>.</p><ul>" + (items or "<li>no suite yet</li>") + "</ul>")


@router.get("/leaderboard/{suite}", response_class=HTMLResponse)
def leaderboard_page(suite: str, session: SessionDep, region: str = "domain", metric: str = "eps_abs",
                     stat: str = Query("mean", pattern="^(mean|std|median|p95|max)$"), split: str | None = None,
                     load_kind: str | None = None):
    try:
        b = lb.build(session, lb.Query(suite=suite, region=region, metric=metric, stat=stat, split=split,
                                       load_kind=load_kind))
    except lb.LeaderboardError as exc:
        raise ApiError(404 if exc.code == "unknown_suite" else 422, exc.code, exc.message, exc.hint) from exc
    head = "".join(f"<th>{h}</th>" for h in ("rank", "method", "team", f"{escape(b['metric'])} {escape(b['stat'])} "
                                             f"[{escape(b['unit'])}] mean(std)", "cases", "missing", "runtime s"))
    rows = "".join(
        f"<tr class='{r['kind']}'><td>{r['rank'] or ''}</td><td>{escape(r['method'])}</td>"
        f"<td>{escape(r['team'] or '')}</td><td>{escape(r['display'])}</td><td>{r['cases_scored']}</td>"
        f"<td>{r['cases_missing']}</td><td>{_runtime(r['mean_runtime_s'])}</td></tr>"
        for r in b["rows"])
    params = {k: v for k, v in dict(suite=suite, region=region, metric=metric, stat=stat, split=split,
                                    load_kind=load_kind).items() if v}
    csv_url = "/api/v1/leaderboard?" + urlencode({**params, "format": "csv"})
    note = "" if b["per_case_visible"] else (
        f"<p>Hidden suite: aggregates over all cases only, rounded to {b['ladder_step']:g}; a team's later "
        f"method is shown only if it beats the team's best by more than that.</p>")
    if b["truth_uncertainty_mm"] is not None:
        note += f"<p class='uncertainty'>Truth uncertainty {b['truth_uncertainty_mm']:.3g} mm: " \
                f"{escape(b['uncertainty_note'])}.</p>"
    return _page(f"{suite} leaderboard",
                 f"<h1>{escape(suite)}</h1><p>region <b>{escape(region)}</b>, {b['n_cases']} case(s), "
                 f"{escape(b['better'])} is better. <a href='{escape(csv_url)}'>CSV</a></p>{note}"
                 f"<table><tr>{head}</tr>{rows}</table>")
