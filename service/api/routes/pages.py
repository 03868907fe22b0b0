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
from .. import svg
from ..deps import ApiError, SessionDep
from ..html import page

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


REGION_ORDER = ("prostate", "periprostatic", "moving", "bladder", "rectum", "domain")
FAIL_FRACTION = 0.5  # a method fails on a case when its prostate mean error exceeds half the mean motion


def _cell(r: dict | None) -> str:
    if r is None:
        return "<td></td>"
    v = "" if r["mean"] is None else f"{r['mean']:.6g}"
    return f"<td data-v='{v}'>{escape(r['display'])}</td>"


def _board(session, suite: str, region: str, metric: str, stat: str = "mean", per_case: bool = False) -> dict | None:
    try:
        return lb.build(session, lb.Query(suite=suite, region=region, metric=metric, stat=stat, per_case=per_case))
    except lb.LeaderboardError:
        return None


def _key(r: dict) -> tuple:
    return r["kind"], r["team"], r["method"]


def _speed_chart(board: dict) -> str:
    pts = {r["method"] + (f" ({r['team']})" if r["team"] else ""): (r["mean_runtime_s"], r["mean"])
           for r in board["rows"] if r["kind"] == "method" and r["mean"] is not None and r["mean_runtime_s"]}
    if not pts:
        return "<p>No method with a declared runtime yet (send <code>runtime_s</code> with the upload).</p>"
    front = svg.pareto_front(list(pts.values()))
    series = [svg.Series(name, [p]) for name, p in pts.items()]
    series.append(svg.Series("Pareto front", front, line=True, colour="#000"))
    return svg.chart(series, "declared runtime [s]", f"{board['region']} ε_abs mean [mm]", xlog=True,
                     ylog=True, title="speed against accuracy", css_class="speed-chart")


def _stability_chart(session, suite: str) -> str:
    """Prostate error against the case's true prostate motion (mean |u|), per method; × marks the first
    case where the error exceeds FAIL_FRACTION of the motion."""
    err = _board(session, suite, "prostate", "eps_abs", per_case=True)
    if err is None or not err["per_case_visible"]:
        return "<p>Per-case scores of this suite are hidden until it is released.</p>"
    motion = next((r["cases"] for r in err["rows"] if r["kind"] == "identity" and r["cases"]), None)
    if not motion:
        return "<p>No scored case yet.</p>"
    series = []
    for r in err["rows"]:
        if r["kind"] != "method" or not r["cases"]:
            continue
        pts = sorted((motion[c], v) for c, v in r["cases"].items() if v is not None and motion.get(c))
        fails = [(x, y, f"fails at {x:.2f} mm (error {y:.2f} mm > {FAIL_FRACTION:g} × motion)")
                 for x, y in pts if y > FAIL_FRACTION * x][:1]
        series.append(svg.Series(r["method"], pts, line=True, marks=fails))
    return svg.chart(series, "true prostate motion, mean |u| [mm]", "prostate ε_abs mean [mm]",
                     title="stability", css_class="stability-chart")


SORT_JS = """<script>
document.querySelectorAll('table.board th[data-col]').forEach(function (th) {
  th.style.cursor = 'pointer';
  th.addEventListener('click', function () {
    var table = th.closest('table'), body = table.tBodies[0], col = +th.dataset.col;
    var asc = th.dataset.dir !== 'asc'; th.dataset.dir = asc ? 'asc' : 'desc';
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = a.cells[col].dataset.v, y = b.cells[col].dataset.v;
      if (x === undefined || x === '') return 1; if (y === undefined || y === '') return -1;
      var d = isNaN(+x) || isNaN(+y) ? String(x).localeCompare(String(y)) : (+x) - (+y);
      return asc ? d : -d;
    });
    rows.forEach(function (r) { body.appendChild(r); });
  });
});
document.querySelectorAll('form.picker select').forEach(function (s) {
  s.addEventListener('change', function () { s.form.submit(); });
});
</script>"""


@router.get("/leaderboard/{suite}", response_class=HTMLResponse)
def leaderboard_page(suite: str, session: SessionDep, region: str = "prostate", metric: str = "eps_abs",
                     stat: str = Query("mean", pattern="^(mean|std|median|p95|max)$")):
    """One table, a column per region (prostate first), with the speed and stability charts."""
    from solver.scoring import METRICS

    try:
        main = lb.build(session, lb.Query(suite=suite, region=region, metric=metric, stat=stat))
    except lb.LeaderboardError as exc:
        raise ApiError(404 if exc.code == "unknown_suite" else 422, exc.code, exc.message, exc.hint) from exc
    regions = [r for r in REGION_ORDER if r in main["regions"]] or [region]
    cols = {r: (main if r == region else _board(session, suite, r, main["metric"], stat)) for r in regions}
    extra = {"ε_rel": _board(session, suite, region, "eps_rel"), "folding": _board(session, suite, "domain",
                                                                                    "fold_fraction")}
    by = {name: {_key(r): r for r in b["rows"]} for name, b in {**cols, **extra}.items() if b is not None}
    head = ["rank", "method", "team"] + [f"{escape(r)}" for r in regions] + list(extra) + ["cases", "runtime s"]
    body = []
    for r in main["rows"]:
        k = _key(r)
        cells = [f"<td data-v='{r['rank'] or ''}'>{r['rank'] or ''}</td>", f"<td class='l'>{escape(r['method'])}</td>",
                 f"<td class='l'>{escape(r['team'] or '')}</td>"]
        cells += [_cell(by.get(c, {}).get(k)) for c in regions] + [_cell(by.get(c, {}).get(k)) for c in extra]
        cells.append(f"<td data-v='{r['cases_scored']}'>{r['cases_scored']}/{main['n_cases']}</td>")
        rt = r["mean_runtime_s"]
        cells.append(f"<td data-v='{'' if rt is None else rt}'>{_runtime(rt)}</td>")
        body.append(f"<tr class='{r['kind']}'>" + "".join(cells) + "</tr>")
    ths = "".join(f"<th data-col='{i}'{' class=l' if i in (1, 2) else ''}>{h}</th>" for i, h in enumerate(head))
    metric_opts = "".join(f"<option value='{m}'{' selected' if m == main['metric'] else ''}>{m}</option>"
                          for m in METRICS if m not in lb.CONTEXT_METRICS)
    region_opts = "".join(f"<option value='{escape(r)}'{' selected' if r == region else ''}>{escape(r)}</option>"
                          for r in main["regions"])
    picker = (f"<form class='picker' method='get'>rank by region <select name='region'>{region_opts}</select> "
              f"metric <select name='metric'>{metric_opts}</select> <noscript><button>show</button></noscript></form>")
    csv_url = "/api/v1/leaderboard?" + urlencode({"suite": suite, "region": region, "metric": main["metric"],
                                                  "stat": stat, "format": "csv"})
    notes = [f"Columns: {escape(main['metric'])} {escape(stat)} [{escape(main['unit'])}] as mean(std) over cases, "
             f"{escape(main['better'])} is better; ranked by <b>{escape(region)}</b>. Click a header to sort.",
             escape(main["coverage_rule"]).capitalize() + "."]
    if main.get("uncertainty_note"):
        notes.append("Truth uncertainty: " + escape(main["uncertainty_note"]) + ".")
    if not main["per_case_visible"]:
        notes.append("Hidden suite: rounded aggregates only (README, Hidden-suite policy).")
    from solver.scoring import REGIONS

    region_doc = "".join(f"<li><b>{escape(r.name)}</b>: {escape(r.description)}</li>" for r in REGIONS.values())
    notes.append("Regions: each organ of the label table (prostate, bladder and rectal walls, tissues), and"
                 f"<ul>{region_doc}</ul>")
    html = (f"<h1>{escape(suite)}</h1>{picker}" + "".join(f"<div class='note'>{n}</div>" for n in notes) +
            f"<table class='board'><thead><tr>{ths}</tr></thead><tbody>{''.join(body)}</tbody></table>"
            f"<p><a href='{escape(csv_url)}'>CSV</a> · <a href='/api/v1/leaderboard?suite={escape(suite)}'>JSON</a></p>"
            f"<h2>Speed against accuracy</h2>{_speed_chart(main)}"
            f"<h2>Stability where methods fail</h2><p>A method fails on a case when its prostate error exceeds "
            f"{FAIL_FRACTION:g} × the true prostate motion (×).</p>{_stability_chart(session, suite)}" + SORT_JS)
    return page(f"{suite} leaderboard", html)
