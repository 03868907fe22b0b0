"""HTML pages of a case (Fig. 2 of the paper: slices with organ contours, true |u|; Fig. 3: a chosen
submission's |ε_abs| map on the same slices) and of a submission.

Hidden cases show metadata only: no image, contour, error map or statistic that comes from the truth.
"""
from __future__ import annotations

import threading
from html import escape
from pathlib import Path

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse
from sqlalchemy import select

from ...exports import truth_visible
from ...models import Submission
from ..deps import MAX_ID, ApiError, CaseIdPath, SessionDep, SessionFactoryDep, SettingsDep, SubmissionIdPath
from ..html import html_errors, page, table
from .cases import get_case_or_404
from .submissions import get_submission

router = APIRouter(tags=["pages"], include_in_schema=False)
_render_lock = threading.Lock()  # matplotlib's pyplot state is process-global
SubmissionQuery = Query(None, ge=1, le=MAX_ID, description="a scored submission of this case: its error map")


def _fmt(v, nd: int = 3) -> str:
    return "" if v is None else escape(f"{v:.{nd}f}") if isinstance(v, float) else escape(str(v))


def _fresh(out: Path, *sources: Path) -> bool:
    return out.exists() and all(out.stat().st_mtime >= p.stat().st_mtime for p in sources)


def case_figure(case, exports_dir: Path) -> Path:
    """PNG of the case's slices (reference and deformed with contours, true |u|), rendered once per bundle."""
    from solver.bundle import BundleReader
    from solver.fields import norm
    from solver.figures import case_panels, render_panels, slice_centre

    out = exports_dir / str(case.id) / "figure.png"
    if _fresh(out, Path(case.path)):
        return out
    with _render_lock, BundleReader(Path(case.path)) as b:
        table_ = b.labels_table
        ref_labels = b.array("reference/labels")
        panels = case_panels(b.array("reference/image"), b.array("deformed/image"), ref_labels,
                             b.array("deformed/labels"), norm(b.array("truth/forward").astype("float64")))
        render_panels(panels, b.grid, table_, slice_centre(ref_labels, table_), out,
                      title=f"{case.case_id}: reference (contours: reference labels), deformed (deformed labels)")
    return out


def error_figure(sub: Submission, settings) -> Path:
    """PNG of a scored submission's |ε_abs| map (Fig. 3) on the case figure's slices, cached per submission."""
    from solver.figures import error_magnitude, error_panel, render_panels, slice_centre

    from ...ingest import Declared, load_submission
    from ...scoring import default_cache

    case = sub.case
    upload = settings.data_dir / sub.file_path
    out = settings.exports_dir / str(case.id) / f"error-{sub.id}.png"
    if _fresh(out, Path(case.path), upload):
        return out
    truth = default_cache(settings).get(case.path)
    field = load_submission(upload, sub.filename, truth.grid, Declared(sub.convention, sub.frame, sub.units))
    eps = error_magnitude(truth.forward, truth.inverse, truth.grid, field, sub.convention)
    del field
    prostate = [k for k, v in truth.labels_table.items() if v == "prostate"]
    inside = truth.valid & (truth.reference_labels == prostate[0]) if prostate else truth.valid
    title = (f"{case.case_id}: |ε_abs| of submission {sub.id} ({sub.method.name}, {sub.convention}); "
             f"{'prostate' if prostate else 'domain'} mean {float(eps[inside].mean()):.3f} mm; grey: not scored")
    with _render_lock:
        render_panels([error_panel(eps, truth.valid, truth.reference_labels, f"|ε_abs| #{sub.id}")], truth.grid,
                      truth.labels_table, slice_centre(truth.reference_labels, truth.labels_table), out, title=title)
    return out


def _scored_submission(session, case, submission_id: int) -> Submission:
    """The submission of the error map: of this case, scored, on a case whose truth is visible."""
    if not truth_visible(case):
        raise ApiError(404, "hidden_case", f"case {case.case_id} is hidden: no error map of its truth",
                       "error maps exist for public cases only")
    sub = session.get(Submission, submission_id)
    if sub is None or sub.case_id != case.id:
        raise ApiError(404, "unknown_submission", f"no submission {submission_id} of case {case.case_id}",
                       f"the case page /cases/{case.case_id} lists its scored submissions")
    if sub.status != "scored":
        raise ApiError(409, "not_scored", f"submission {submission_id} is {sub.status}, not scored",
                       "an error map exists once the submission is scored")
    return sub


def _error_section(session, c, submission: int | None) -> str:
    subs = session.scalars(select(Submission).where(Submission.case_id == c.id, Submission.status == "scored")
                           .order_by(Submission.id.desc()).limit(200)).all()
    if not subs:
        return "<h2>Error maps</h2><p>No scored submission of this case yet.</p>"
    opts = "".join(f"<option value='{s.id}'{' selected' if s.id == submission else ''}>#{s.id} "
                   f"{escape(s.method.name)} ({escape(s.method.team.name)})</option>" for s in subs)
    html = ("<h2>Error maps</h2><p>The composition of a submitted field with the truth, |ε_abs(x)| (the paper's "
            "Fig. 3), as scored, on the slices above.</p><form class='error-picker' method='get'>submission "
            f"<select name='submission' onchange='this.form.submit()'><option value=''>choose</option>{opts}</select>"
            " <noscript><button>show</button></noscript></form>")
    if submission is not None:
        sub = _scored_submission(session, c, submission)
        html += (f"<p>Submission <a href='/submissions/{sub.id}'>#{sub.id}</a>: {escape(sub.method.name)} "
                 f"({escape(sub.method.team.name)}), declared convention={escape(sub.convention)}, "
                 f"frame={escape(sub.frame)}, units={escape(sub.units)}.</p>"
                 f"<img class='error-map' alt='error map of submission {sub.id}' "
                 f"src='/cases/{escape(c.case_id)}/error.png?submission={sub.id}'>")
    return html


@router.get("/cases/{case_id}")
@html_errors
def case_page(case_id: CaseIdPath, session: SessionDep, request: Request, submission: int | None = SubmissionQuery):
    """Metadata, files, Fig. 2 slices and (with ``?submission=ID``) that submission's error map."""
    c = get_case_or_404(session, case_id)
    visible = truth_visible(c)
    g = c.grid
    meta = [["suite", f"<a href='/leaderboard/{escape(c.suite.name)}'>{escape(c.suite.name)}</a>"],
            ["split / visibility", escape(f"{c.split} / {c.visibility}")],
            ["load", escape(f"{c.load_kind} x{c.load_scale}" if c.load_scale is not None else c.load_kind)],
            ["grid", escape(f"{g.get('size')} voxels of {g.get('spacing')} mm")],
            ["organs", escape(", ".join(map(str, c.organs)))]]
    if visible:
        meta.append(["max |u| in the domain (magnitude_mm)", _fmt(c.magnitude_mm, 2) + " mm"])
        floor = (c.truth_self_score or {}).get("prostate", {}).get("eps_abs", {}) if c.truth_self_score else {}
        if floor:
            meta.append(["perfect-method floor, prostate ε mean", _fmt(floor.get("mean"), 4) + " mm"])
    files = "".join(f"<li><a href='/api/v1/cases/{escape(c.case_id)}/files/{n}'>{n}</a></li>"
                    for n in ("reference.nii.gz", "deformed.nii.gz", "reference_labels.nii.gz"))
    body = (f"<h1>Case {escape(c.case_id)}</h1>" + table(["", ""], meta, left=2) +
            f"<h2>Files</h2><ul>{files}</ul><p>Register with fixed = deformed.nii.gz and moving = reference.nii.gz "
            "and upload the displacement field (convention=inverse); see <a href='/howto'>how to submit</a>.</p>")
    if visible:
        body += (f"<h2>Slices through the prostate</h2><img class='case-figure' alt='slices of {escape(c.case_id)}' "
                 f"src='/cases/{escape(c.case_id)}/figure.png'>" + _error_section(session, c, submission))
    else:
        if submission is not None:
            _scored_submission(session, c, submission)  # raises hidden_case
        body += "<p>Hidden case: the truth, its statistics, the deformed labels and error maps are not shown.</p>"
    return page(f"case {c.case_id}", body)


@router.get("/cases/{case_id}/figure.png", response_class=FileResponse)
def case_figure_png(case_id: CaseIdPath, session: SessionDep, settings: SettingsDep):
    """PNG figure of a public case's truth; 404 for a hidden case."""
    c = get_case_or_404(session, case_id)
    if not truth_visible(c):
        raise ApiError(404, "hidden_case", f"case {case_id} is hidden: no figure of its truth",
                       "figures exist for public cases only")
    return FileResponse(case_figure(c, settings.exports_dir), media_type="image/png")


@router.get("/cases/{case_id}/error.png", response_class=FileResponse)
def error_png(case_id: CaseIdPath, session: SessionDep, settings: SettingsDep,
              submission: int = Query(..., ge=1, le=MAX_ID)):
    """PNG of a scored submission's |ε_abs| map; public cases only."""
    sub = _scored_submission(session, get_case_or_404(session, case_id), submission)
    return FileResponse(error_figure(sub, settings), media_type="image/png")


@router.get("/submissions/{submission_id}")
@html_errors
def submission_page(submission_id: SubmissionIdPath, factory: SessionFactoryDep, request: Request):
    """HTML page of one submission: declaration, status and scores."""
    s = get_submission(submission_id, factory)
    meta = [["case", f"<a href='/cases/{escape(s.case_id)}'>{escape(s.case_id)}</a>"],
            ["method / team", escape(f"{s.method} / {s.team}")], ["status", escape(s.status)],
            ["declared", escape(f"convention={s.convention}, frame={s.frame}, units={s.units}")],
            ["runtime (declared)", _fmt(s.runtime_s, 1) + " s" if s.runtime_s is not None else ""]]
    body = f"<h1>Submission {s.id}</h1>" + table(["", ""], meta, left=2)
    if s.error:
        body += f"<div class='warn'><b>Failed:</b> {escape(s.error)}</div>"
    for w in s.warnings:
        text = w.get("message", str(w)) if isinstance(w, dict) else str(w)
        body += f"<div class='warn'>{escape(text)}</div>"
    if s.scores_hidden:
        body += "<p>Hidden suite: per-case scores are not shown.</p>"
    elif s.scores:
        rows = []
        for region, m in s.scores.items():
            e = m.get("eps_abs", {})
            rows.append([escape(region), _fmt(e.get("mean")), _fmt(e.get("std")), _fmt(e.get("p95")),
                         _fmt(m.get("eps_rel", {}).get("mean")), _fmt(m.get("fold_fraction", {}).get("mean"), 4)])
        body += "<h2>Scores</h2>" + table(["region", "ε mean mm", "ε std mm", "ε p95 mm", "ε_rel mean",
                                           "fold fraction"], rows)
        with factory() as session:
            case = get_case_or_404(session, s.case_id)
            if truth_visible(case):
                body += f"<p><a href='/cases/{escape(s.case_id)}?submission={s.id}'>error map on the case page</a></p>"
    return page(f"submission {s.id}", body)
