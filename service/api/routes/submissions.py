"""Uploads of recovered fields, and their status and scores."""
from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from sqlalchemy.exc import IntegrityError

from ... import crud, dedupe, names
from ...backlog import check_backlog
from ...config import Settings
from ...db import writing
from ...ingest import Declared, IngestError, validate_submission
from ...models import Submission
from ...outbox import stage as stage_dispatch
from ...queue import enqueue
from ...schemas import ErrorResponse, SubmissionAccepted, SubmissionPublic
from ...storage import FILE_FIELD, ReceivedUpload, commit_upload, receive_upload
from ...validation import ValidationReport
from ..deps import ApiError, CaseIdPath, CurrentTeam, SessionFactoryDep, SettingsDep, SubmissionIdPath
from .cases import get_case_or_404

log = logging.getLogger(__name__)
router = APIRouter(tags=["submissions"])

UPLOAD_FORM = {
    "requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": [FILE_FIELD, "method"],
        "properties": {
            FILE_FIELD: {"type": "string", "format": "binary",
                         "description": "displacement field: .nii.gz/.nii, .mha/.nrrd, .h5, .npz or .npy"},
            "method": {"type": "string", "example": "my-demons",
                       "description": "method name; created for your team if absent"},
            "convention": {"type": "string", "enum": ["inverse", "forward"], "default": "inverse"},
            "frame": {"type": "string", "enum": ["lps", "ras"], "default": "lps"},
            "units": {"type": "string", "enum": ["mm", "voxel"], "default": "mm"},
            "runtime_s": {"type": "number", "example": 12.5, "description": "declared wall time of the method"},
        }}}}},
}
ERRORS = {s: {"model": ErrorResponse} for s in (400, 401, 404, 413, 415, 422, 429, 431, 503, 507)}


@dataclass
class _Form:
    method: str
    declared: Declared
    runtime_s: float | None


def _declared(fields: dict[str, str]) -> Declared:
    return Declared(*((fields.get(k) or default).strip().lower()
                      for k, default in (("convention", "inverse"), ("frame", "lps"), ("units", "mm"))))


def _parse_form(fields: dict[str, str]) -> _Form:
    method = fields.get("method", "").strip()
    if not method:
        raise IngestError("missing_method", "form field 'method' is required", "add -F method=NAME")
    names.check_method_name(method)  # the one rule for method names (service.names)
    declared = _declared(fields)
    runtime = None
    if fields.get("runtime_s"):
        try:
            runtime = float(fields["runtime_s"])
        except ValueError:
            runtime = math.nan
        if not math.isfinite(runtime) or runtime < 0:
            raise IngestError("bad_runtime", f"runtime_s={fields['runtime_s']!r} is not a non-negative number",
                              "send the wall time in seconds, e.g. -F runtime_s=12.5")
    return _Form(method, declared, runtime)


def _limit(factory, settings: Settings, case_id: str):
    with factory() as s:
        case = get_case_or_404(s, case_id)
        check_backlog(s, settings)  # 429 before the body is read
        return case.id, settings.upload_limit_bytes(crud.largest_case_voxels(s))


def _check_limit(limit: int, used: int | None, who: str, suite: str) -> None:
    if limit and used is not None and used >= limit:
        raise ApiError(429, "rate_limited", f"{who} reached {limit} submissions to suite {suite} today (UTC)",
                       "try again tomorrow, or ask the organisers", headers={"Retry-After": "3600"})


def _accept(factory, settings: Settings, team, case_id: str, up: ReceivedUpload) -> tuple[int, bool]:
    """Validate, then store. Returns (submission id, is_new). Nothing is stored when this raises."""
    form = _parse_form(up.fields)
    with factory() as s:
        case = get_case_or_404(s, case_id)
        grid = _grid(case.grid)
        method = crud.get_method(s, team, form.method)
        dup = crud.find_duplicate(s, method.id, case.id, up.sha256, form.declared) if method is not None else None
        if dup is not None:  # same file, same declaration, not superseded (service.dedupe)
            return dup.id, False
        _check_limit(settings.submissions_per_day, method and crud.submissions_today(s, method.id, case.suite_id),
                     f"method {form.method!r}", case.suite.name)
        # over all the team's methods too, so that a new method name does not lift the limit
        _check_limit(settings.team_submissions_per_day, crud.team_submissions_today(s, team.id, case.suite_id),
                     f"team {team.name!r}", case.suite.name)
    # Heavy part outside any DB session: the scorer's own checks, without its float64 copy.
    validate_submission(up.path, up.filename, grid)
    with writing(factory()) as s:
        case = get_case_or_404(s, case_id)
        try:
            method = crud.get_or_create_method(s, team, form.method)
            s.commit()
        except IntegrityError:  # a concurrent first upload created the same method
            s.rollback()
            method = crud.get_method(s, team, form.method)
        s.commit()  # end any read; the next transaction reads then writes, so it must begin as a writer
        writing(s)  # (SQLite: a deferred read-then-write transaction fails at once when another wrote)
        crud.reserve_hidden_slot(s, method, case, up.sha256, form.declared)  # README "Hidden-suite policy"
        dup = crud.find_duplicate(s, method.id, case.id, up.sha256, form.declared)  # again, under the lock
        if dup is not None:
            s.rollback()
            return dup.id, False
        key = dedupe.new_key(s, method.id, case.id, up.sha256)  # the file's sha256, or a derived key if taken
        rel = commit_upload(up, settings.data_dir, case.id)
        sub = Submission(method_id=method.id, case_id=case.id, file_path=str(rel), filename=up.filename,
                         size_bytes=up.size, sha256=key, format=up.format, convention=form.declared.convention,
                         frame=form.declared.frame, units=form.declared.units, runtime_s=form.runtime_s)
        s.add(sub)
        stage_dispatch(s, sub, settings)  # broker mode: the intent to publish, in this same transaction
        try:
            s.commit()
        except IntegrityError:  # a concurrent identical upload won the race
            s.rollback()
            up.discard()
            dup = crud.find_duplicate(s, method.id, case.id, up.sha256, form.declared)
            if dup is None:
                raise
            return dup.id, False
        except BaseException:  # no row: leave no orphaned file behind
            s.rollback()
            up.discard()
            raise
        return sub.id, True


def _grid(d: dict):
    from solver.grid import Grid

    return Grid.from_dict(d)


@router.post("/cases/{case_id}/submissions", status_code=202, response_model=SubmissionAccepted,
             responses={200: {"model": SubmissionAccepted, "description": "duplicate: the existing submission"},
                        **ERRORS},
             openapi_extra=UPLOAD_FORM, summary="Upload a recovered displacement field for scoring")
async def create_submission(case_id: CaseIdPath, request: Request, team: CurrentTeam, factory: SessionFactoryDep,
                            settings: SettingsDep):
    """Upload a displacement field for a case (multipart); 202 with the queued submission."""
    case_pk, limit = await run_in_threadpool(_limit, factory, settings, case_id)
    declared_len = request.headers.get("content-length")
    if declared_len and declared_len.isdigit() and int(declared_len) > limit + 1024 * 1024:
        raise IngestError("too_large", f"upload of {int(declared_len) / 2**20:.1f} MiB exceeds the limit of "
                          f"{limit / 2**20:.1f} MiB", "send a float32 field on the case grid")
    up = await receive_upload(request.headers.get("content-type", ""), request.stream(),
                              settings.uploads_dir / ".tmp", limit)
    try:
        sid, new = await run_in_threadpool(_accept, factory, settings, team, case_id, up)
    finally:
        if up.path.name.startswith("tmp-"):
            up.discard()
    if new:
        enqueue(sid, settings)  # after the commit, never before
    body = SubmissionAccepted(id=sid, status="queued" if new else await run_in_threadpool(_status, factory, sid),
                              status_url=f"/api/v1/submissions/{sid}", duplicate=not new, sha256=up.sha256)
    return JSONResponse(body.model_dump(), status_code=202 if new else 200,
                        headers={"Location": body.status_url})


def _status(factory, sid: int) -> str:
    with factory() as s:
        return s.get(Submission, sid).status


@router.get("/submissions/{submission_id}", response_model=SubmissionPublic, responses={404: {"model": ErrorResponse}},
            summary="Status, error, warnings and per-region scores of a submission")
def get_submission(submission_id: SubmissionIdPath, factory: SessionFactoryDep):
    """One submission with its status and scores; 404 if unknown."""
    from solver.scoring import METRIC_VERSION
    with factory() as s:
        sub = s.get(Submission, submission_id)
        if sub is None:
            raise ApiError(404, "unknown_submission", f"no submission {submission_id}", "")
        suite = sub.case.suite
        hidden = not suite.per_case_scores_visible
        scores = None if hidden or sub.status != "scored" else crud.scores_of(s, sub.id)
        version = None if scores is None else crud.scores_metric_version(s, sub.id)
        newer = dedupe.superseded_by(s, sub)  # a newer scored submission of its method is on the board
        status = "superseded" if newer is not None and sub.status == "scored" else sub.status
        return SubmissionPublic(
            id=sub.id, case_id=sub.case.case_id, suite=suite.name, team=sub.method.team.name, method=sub.method.name,
            status=status, superseded_by=newer, error=sub.error, warnings=sub.warnings or [], format=sub.format,
            convention=sub.convention, frame=sub.frame, units=sub.units, runtime_s=sub.runtime_s,
            sha256=dedupe.file_sha256(s, sub),
            size_bytes=sub.size_bytes, attempts=sub.attempts, created_at=sub.created_at, started_at=sub.started_at,
            finished_at=sub.finished_at, scores_hidden=hidden, scores=scores, metric_version=version,
            current_metric_version=METRIC_VERSION)


# -- dry run (POST /validate): same form, reader and limits, nothing stored, no quota ----------------
VALIDATE_FORM = {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "required": [FILE_FIELD, "case"],
    "properties": {"case": {"type": "string", "example": "pelvis-quick-c00-exp1",
                            "description": "a PUBLIC case id (hidden cases are refused: the report shows scores)"},
                   **{k: v for k, v in UPLOAD_FORM["requestBody"]["content"]["multipart/form-data"]["schema"]
                      ["properties"].items() if k in (FILE_FIELD, "convention", "frame", "units")}}}}}}}
_dry_runs = threading.BoundedSemaphore(1)  # one synchronous dry run at a time in this process


def _validate_limit(factory, settings: Settings) -> int:
    with factory() as s:
        return settings.upload_limit_bytes(crud.largest_case_voxels(s))


def _dry_run(factory, settings: Settings, up: ReceivedUpload) -> dict:
    from ...scoring import default_cache
    from ...validation import dry_run

    case_id = (up.fields.get("case") or "").strip()
    if not case_id:
        raise IngestError("missing_case", "form field 'case' is required", "add -F case=CASE_ID (a public case)")
    declared = _declared(up.fields)
    with factory() as s:
        case = get_case_or_404(s, case_id)
        if not (case.visibility == "public" and case.suite.visibility == "public"):
            raise ApiError(403, "hidden_case", f"case {case_id} belongs to the hidden suite {case.suite.name}: a dry "
                           "run reports scores and diagnostics, which would reveal its truth",
                           "validate on a public case of the same grid, then upload to the hidden case")
        grid, bundle = _grid(case.grid), case.path
    if not _dry_runs.acquire(blocking=False):
        raise ApiError(429, "busy", "another dry run is being scored on this server", "try again in a few seconds",
                       headers={"Retry-After": "5"})
    try:
        return dry_run(up.path, up.filename, case_id, grid, lambda: default_cache(settings).get(bundle), declared)
    finally:
        _dry_runs.release()


@router.post("/validate", response_model=ValidationReport, responses={**ERRORS, 403: {"model": ErrorResponse}},
             openapi_extra=VALIDATE_FORM, summary="Dry run on a public case: checks, diagnostics and the score it "
             "would get; nothing stored, no quota used")
async def validate_upload(request: Request, team: CurrentTeam, factory: SessionFactoryDep, settings: SettingsDep):
    """Check an upload against a case without storing or scoring it (a dry run)."""
    limit = await run_in_threadpool(_validate_limit, factory, settings)
    declared_len = request.headers.get("content-length")
    if declared_len and declared_len.isdigit() and int(declared_len) > limit + 1024 * 1024:
        raise IngestError("too_large", f"upload of {int(declared_len) / 2**20:.1f} MiB exceeds the limit of "
                          f"{limit / 2**20:.1f} MiB", "send a float32 field on the case grid")
    up = await receive_upload(request.headers.get("content-type", ""), request.stream(),
                              settings.uploads_dir / ".tmp", limit)
    try:
        return await run_in_threadpool(_dry_run, factory, settings, up)
    finally:
        up.discard()
