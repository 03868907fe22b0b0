"""The HTML page of one method: description, declared parameters, scores per case, submission history.

Every number on it comes from :func:`service.api.routes.methods.method_detail`, the JSON of
``GET /api/v1/methods/{id}``, so the page and the API cannot disagree.
"""
from __future__ import annotations

import json
from html import escape

from fastapi import APIRouter, Request

from ..deps import SessionDep
from ..html import html_errors, page, table
from .methods import MethodDetail, MethodIdPath, method_detail

router = APIRouter(tags=["pages"], include_in_schema=False)
REGION_ORDER = ("prostate", "periprostatic", "moving", "bladder", "rectum", "domain")


def _num(v: float | None, nd: int = 3) -> str:
    return "" if v is None else f"{v:.{nd}f}"


def _regions(scores: dict) -> list[str]:
    first = [r for r in REGION_ORDER if r in scores]
    return first + sorted(r for r in scores if r not in first)


def score_rows(d: MethodDetail) -> tuple[list[list[str]], list[str]]:
    """Rows (case, region, ε_abs mean, ε_abs std, ε_rel mean, fold fraction) in page order, and row classes."""
    rows, classes = [], []
    for c in d.cases:
        for i, region in enumerate(_regions(c.scores)):
            m = c.scores[region]
            e = m.get("eps_abs", {})
            case = (f"<a href='/cases/{escape(c.case_id)}?submission={c.submission_id}'>{escape(c.case_id)}</a>"
                    if i == 0 else "")
            rows.append([case, escape(region), _num(e.get("mean")), _num(e.get("std")),
                         _num(m.get("eps_rel", {}).get("mean")), _num(m.get("fold_fraction", {}).get("mean"), 4),
                         f"<a href='/submissions/{c.submission_id}'>#{c.submission_id}</a>" if i == 0 else ""])
            classes.append("case-start" if i == 0 else "")
    return rows, classes


def _history(d: MethodDetail) -> str:
    rows = []
    for h in d.history:
        status = escape(h.status) + (f" · superseded by <a href='/submissions/{h.superseded_by}'>#{h.superseded_by}"
                                     "</a>" if h.superseded_by else "")
        rows.append([f"<a href='/submissions/{h.id}'>#{h.id}</a>", escape(h.created_at.isoformat(" ", "seconds")),
                     f"<a href='/cases/{escape(h.case_id)}'>{escape(h.case_id)}</a>", status,
                     escape(f"{h.convention}, {h.frame}, {h.units}"),
                     "" if h.runtime_s is None else f"{h.runtime_s:.1f}"])
    if not rows:
        return "<p>No submission yet.</p>"
    return table(["submission", "uploaded (UTC)", "case", "status", "declared", "runtime s"], rows, left=5,
                 css_class="history")


@router.get("/methods/{method_id}")
@html_errors
def method_page(method_id: MethodIdPath, session: SessionDep, request: Request):
    """Description, declared parameters, per-case scores (prostate first) and history of one method."""
    d = method_detail(session, method_id)
    suites = sorted({c.suite for c in d.cases} | {h.suite for h in d.history})
    boards = " · ".join(f"<a href='/leaderboard/{escape(s)}'>{escape(s)}</a>" for s in suites) or "none yet"
    meta = [["team", escape(d.team)], ["version", escape(d.version)],
            ["url", f"<a href='{escape(d.url)}' rel='nofollow'>{escape(d.url)}</a>" if d.url.startswith(("https://",
                                                                                                  "http://")) else
             escape(d.url)],
            ["created (UTC)", escape(d.created_at.isoformat(" ", "seconds"))], ["leaderboards", boards]]
    params = json.dumps(d.parameters, indent=2, sort_keys=True, ensure_ascii=False)
    rows, classes = score_rows(d)
    scores = (table(["case", "region", "ε_abs mean mm", "ε_abs std mm", "ε_rel mean", "fold fraction", "submission"],
                    rows, left=2, css_class="method-scores", row_classes=classes) if rows else
              "<p>No scored case whose per-case scores are visible.</p>")
    if d.hidden_cases_scored:
        scores += (f"<p class='muted'>Also scored on {d.hidden_cases_scored} case(s) of hidden suites: their per-case "
                   "scores stay private until the suite is released.</p>")
    body = (f"<h1>{escape(d.name)}</h1><p>{escape(d.description) or '<span class=muted>no description</span>'}</p>"
            + table(["", ""], meta, left=2) +
            f"<h2>Parameters (as declared)</h2><pre class='parameters'>{escape(params)}</pre>"
            "<h2>Scores per case</h2><p>The scores the leaderboard uses: the latest scored submission per case; "
            "ε_abs = |d̂'(d(x)) − x| over the region's voxels, ε_rel = ε_abs/|u| where |u| &gt; 0.5 mm, fold fraction "
            "= share of voxels with det J ≤ 0. A case links to its error map.</p>" + scores +
            f"<h2>History</h2>{_history(d)}"
            f"<p><a href='/api/v1/methods/{d.id}'>JSON</a></p>")
    return page(f"method {d.name}", body)
