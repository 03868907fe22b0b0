from __future__ import annotations

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse
from sqlalchemy import select

from ... import crud
from ...exports import export_file, servable_files
from ...models import Case, Suite
from ...schemas import CasePublic, ErrorResponse
from ..deps import ApiError, CaseIdPath, FileNamePath, SessionDep, SettingsDep

router = APIRouter(prefix="/cases", tags=["cases"])
NOT_FOUND = {404: {"model": ErrorResponse}}


def truth_public(c: Case) -> bool:
    """Whether statistics of the case's truth (max |u|, the self-score) may be shown: public cases of
    public suites only. Releasing a hidden suite releases scores, not its truth."""
    return c.visibility == "public" and c.suite.visibility == "public"


def case_public(c: Case) -> CasePublic:
    """A case as the API shows it: truth-derived figures only when the truth is public."""
    public = truth_public(c)
    return CasePublic(case_id=c.case_id, suite=c.suite.name, grid=c.grid, organs=c.organs, load_kind=c.load_kind,
                      load_scale=c.load_scale, magnitude_mm=c.magnitude_mm if public else None, split=c.split,
                      visibility=c.visibility, truth_self_score=c.truth_self_score if public else None,
                      solver_version=c.solver_version,
                      files={n: f"/api/v1/cases/{c.case_id}/files/{n}" for n in servable_files(c)})


def get_case_or_404(session, case_id: str) -> Case:
    """The case with this id, or an ``unknown_case`` 404."""
    c = crud.get_case(session, case_id)
    if c is None:
        raise ApiError(404, "unknown_case", f"no case {case_id!r}", "GET /api/v1/cases lists the cases")
    return c


@router.get("", response_model=list[CasePublic], summary="Cases, optionally of one suite")
def list_cases(session: SessionDep, suite: str | None = Query(None, examples=["pelvis-v1"])):
    """All cases, optionally of one suite, ordered by case id."""
    q = select(Case).join(Suite).order_by(Case.case_id)
    if suite:
        q = q.where(Suite.name == suite)
    return [case_public(c) for c in session.scalars(q)]


@router.get("/{case_id}", response_model=CasePublic, responses=NOT_FOUND,
            summary="A case: grid, organs, load kind, magnitude, split, visibility, truth_self_score")
def get_case(case_id: CaseIdPath, session: SessionDep):
    """One case by id."""
    return case_public(get_case_or_404(session, case_id))


@router.get("/{case_id}/files/{name}", response_class=FileResponse, responses={
    200: {"content": {"application/gzip": {"example": "(binary .nii.gz)"}},
          "description": "NIfTI file with the case geometry"}, **NOT_FOUND},
    summary="Download reference.nii.gz, deformed.nii.gz, reference_labels.nii.gz "
            "(and, for public suites, truth_forward/truth_inverse/truth_valid/deformed_labels)")
def get_case_file(case_id: CaseIdPath, name: FileNamePath, session: SessionDep, settings: SettingsDep):
    """Download one of a case's servable files (images, masks; truth only for public cases)."""
    case = get_case_or_404(session, case_id)
    if name not in servable_files(case):
        raise ApiError(404, "unknown_file", f"case {case_id} has no downloadable file {name!r}",
                       "available: " + ", ".join(servable_files(case)))
    path = export_file(case, name, settings.exports_dir)  # a sync route: this runs in the thread pool
    return FileResponse(path, media_type="application/gzip", filename=f"{case.case_id}_{name}")
