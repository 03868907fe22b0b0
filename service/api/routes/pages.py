"""HTML pages: the home page (what is measured, the suites), the how-to guide, and a suite's leaderboard."""
from __future__ import annotations

from html import escape
from pathlib import Path
from urllib.parse import urlencode

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse
from sqlalchemy import select
from sqlalchemy.orm import selectinload

from ... import leaderboard as lb
from ...models import Method, Suite
from .. import svg
from ..deps import ApiError, SessionDep
from ..html import html_errors, page
from . import method_pages

router = APIRouter(tags=["pages"], include_in_schema=False)
router.include_router(method_pages.router)  # /methods/{id}: included here, so the app's router list stays as it is
HOWTO = "docs/howto.md"  # the one source of the guide: rendered at /howto, linked from the README

PAPER = ("<p>PhysReg Bench implements the validation method of Lee, Lin and Foskey, <i>Physically-Based "
         "Validation of Deformable Medical Image Registration</i>, MICCAI 2008:</p><ol class='method'>"
         "<li>A male pelvis (prostate, bladder, rectum, bones, soft tissue, fat) is meshed and simulated as linear "
         "elastic bodies (finite elements; neo-Hookean where strains get large).</li>"
         "<li>Loads on bladder and rectum (a new filling, a pressure) move the prostate through the tissue only; "
         "the FEM solution is the true displacement d.</li>"
         "<li>d deforms the reference CT into a deformed CT, with its own noise.</li>"
         "<li>A registration method registers the deformed image back to the reference and returns its field "
         "d̂'.</li>"
         "<li>Its error is the composition ε(x) = |d̂'(d(x)) − x| in mm (and ε/|d| relative), reported per organ: "
         "what the method got wrong about where tissue went, not how similar the images look.</li></ol>")


def _runtime(v: float | None) -> str:
    return "" if v is None else f"{v:.1f}"


def _uncertainty(session, suite: str) -> str:
    try:
        b = lb.build(session, lb.Query(suite=suite, region="prostate", metric="eps_abs"))
    except lb.LeaderboardError:
        return ""
    u = b.get("truth_uncertainty_mm")
    return "" if u is None else f"{u:.3g} mm"


@router.get("/", response_class=HTMLResponse)
def index(session: SessionDep):
    """What the benchmark measures, its suites, and how to submit."""
    rows = []
    for s in session.scalars(select(Suite).options(selectinload(Suite.cases)).order_by(Suite.name)):
        public = sum(c.visibility == "public" for c in s.cases)
        vis = s.visibility + (" (released)" if s.visibility == "hidden" and s.released else "")
        rows.append(f"<tr><td class='l'><a href='/leaderboard/{escape(s.name)}'>{escape(s.name)}</a></td>"
                    f"<td class='l'>{escape(s.description)}</td><td>{len(s.cases)}</td><td>{public}</td>"
                    f"<td>{len(s.cases) - public}</td><td class='l'>{escape(vis)}</td>"
                    f"<td>{escape(_uncertainty(session, s.name))}</td></tr>")
    suites = ("<table class='suites'><thead><tr><th class='l'>suite</th><th class='l'>description</th><th>cases</th>"
              "<th>public</th><th>hidden</th><th class='l'>visibility</th><th>truth uncertainty (prostate)</th></tr>"
              "</thead><tbody>" + "".join(rows) + "</tbody></table>") if rows else "<p>No suite yet.</p>"
    body = ("<h1>PhysReg Bench</h1><p>An open benchmark of deformable image registration whose ground truth "
            "comes from physics, not from image similarity.</p><h2>What it measures</h2>" + PAPER +
            "<h2>Suites</h2><p>Each suite has a leaderboard. A public suite serves its images and its truth's "
            "statistics; a hidden suite (<code>NAME-test</code>) never serves its truth, and its per-case scores stay "
            "private until it is released. Differences smaller than the truth uncertainty are not significant.</p>"
            + suites + "<h2>How to submit</h2><p>Download a case's <code>reference.nii.gz</code> and "
            "<code>deformed.nii.gz</code>, register with fixed = deformed and moving = reference, upload the "
            "displacement field. The <a href='/howto'>guide</a> shows it for SimpleITK, elastix, ANTs, "
            "VoxelMorph/MONAI and NiftyReg; the API is at <a href='/docs'>/docs</a>.</p>")
    return page("PhysReg Bench", body)


def _howto_path() -> Path | None:
    for root in (Path(__file__).resolve().parents[3], Path.cwd()):
        if (root / HOWTO).is_file():
            return root / HOWTO
    return None


@router.get("/howto", response_class=HTMLResponse)
@html_errors
def howto(request: Request):
    """The "How to submit" guide, rendered from docs/howto.md."""
    from markdown_it import MarkdownIt

    path = _howto_path()
    if path is None:
        raise ApiError(404, "no_guide", f"{HOWTO} is not installed beside the service",
                       "run from a checkout of the repository (the guide is docs/howto.md)")
    html = MarkdownIt("commonmark", {"html": False}).enable("table").render(path.read_text(encoding="utf-8"))
    return page("How to submit", f"<article class='howto'>{html}</article>")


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


def _method_ids(session, rows: list[dict]) -> dict[tuple[str, str], int]:
    """(team, method name) -> method id, for the board's links to /methods/{id}."""
    q = select(Method).options(selectinload(Method.team))
    names = {r["method"] for r in rows if r["kind"] == "method"}
    return {(m.team.name, m.name): m.id for m in session.scalars(q.where(Method.name.in_(names)))} if names else {}


def _method_cell(r: dict, ids: dict) -> str:
    mid = ids.get((r["team"], r["method"])) if r["kind"] == "method" else None
    name = escape(r["method"])
    link = f"<a href='/methods/{mid}'>{name}</a>" if mid else name
    return f"<td class='l'>{link}</td>"


@router.get("/leaderboard/{suite}", response_class=HTMLResponse)
@html_errors
def leaderboard_page(suite: str, session: SessionDep, request: Request, region: str = "prostate", metric: str = "eps_abs",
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
    ids = _method_ids(session, main["rows"])
    for r in main["rows"]:
        k = _key(r)
        cells = [f"<td data-v='{r['rank'] or ''}'>{r['rank'] or ''}</td>", _method_cell(r, ids),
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
    if main.get("truth_uncertainty_mm") is not None:
        notes.append(f"<span class='uncertainty'>Truth uncertainty {main['truth_uncertainty_mm']:.3g} mm: "
                     f"{escape(main['uncertainty_note'])}.</span>")
    if not main["per_case_visible"]:
        notes.append(f"Hidden suite: aggregates over all cases only, rounded to {main['ladder_step']:g}; a team's "
                     "later method is shown only if it beats the team's best by more than that (README, "
                     "Hidden-suite policy).")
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
