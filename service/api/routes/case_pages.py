"""HTML pages of a case (Fig. 2 of the paper: slices with organ contours, true |u|) and of a submission.

Hidden cases show metadata only: no image, contour or statistic that comes from the truth.
"""
from __future__ import annotations

import threading
from html import escape
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from ...exports import truth_visible
from ..deps import ApiError, CaseIdPath, SessionDep, SessionFactoryDep, SettingsDep, SubmissionIdPath
from ..html import page, table
from .cases import get_case_or_404
from .submissions import get_submission

router = APIRouter(tags=["pages"], include_in_schema=False)
_render_lock = threading.Lock()  # matplotlib's pyplot state is process-global


def _fmt(v, nd: int = 3) -> str:
    return "" if v is None else escape(f"{v:.{nd}f}") if isinstance(v, float) else escape(str(v))


def case_figure(case, exports_dir: Path) -> Path:
    """PNG of the case's slices (reference and deformed with contours, true |u|), rendered once per bundle."""
    from solver.bundle import BundleReader
    from solver.fields import norm
    from solver.figures import case_panels, render_panels, slice_centre

    out = exports_dir / str(case.id) / "figure.png"
    bundle = Path(case.path)
    if out.exists() and out.stat().st_mtime >= bundle.stat().st_mtime:
        return out
    with _render_lock, BundleReader(bundle) as b:
        table_ = b.labels_table
        ref_labels = b.array("reference/labels")
        panels = case_panels(b.array("reference/image"), b.array("deformed/image"), ref_labels,
                             b.array("deformed/labels"), norm(b.array("truth/forward").astype("float64")))
        render_panels(panels, b.grid, table_, slice_centre(ref_labels, table_), out,
                      title=f"{case.case_id}: reference (contours: reference labels), deformed (deformed labels)")
    return out


@router.get("/cases/{case_id}")
def case_page(case_id: CaseIdPath, session: SessionDep):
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
            "and upload the displacement field (convention=inverse); see <a href='/docs'>/docs</a>.</p>")
    if visible:
        body += (f"<h2>Slices through the prostate</h2><img alt='slices of {escape(c.case_id)}' "
                 f"src='/cases/{escape(c.case_id)}/figure.png'>")
    else:
        body += "<p>Hidden case: the truth, its statistics and the deformed labels are not shown.</p>"
    return page(f"case {c.case_id}", body)


@router.get("/cases/{case_id}/figure.png", response_class=FileResponse)
def case_figure_png(case_id: CaseIdPath, session: SessionDep, settings: SettingsDep):
    c = get_case_or_404(session, case_id)
    if not truth_visible(c):
        raise ApiError(404, "hidden_case", f"case {case_id} is hidden: no figure of its truth",
                       "figures exist for public cases only")
    return FileResponse(case_figure(c, settings.exports_dir), media_type="image/png")


@router.get("/submissions/{submission_id}")
def submission_page(submission_id: SubmissionIdPath, factory: SessionFactoryDep):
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
    return page(f"submission {s.id}", body)
