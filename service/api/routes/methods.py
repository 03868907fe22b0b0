"""Methods: create, list, and one method's detail (its scores per case and its submission history).

A method's per-case scores are those the leaderboard uses (``latest_scores``: its latest scored
submission per case), for cases whose per-case scores are visible (public suites, released hidden
ones). Its history lists every submission; a scored one that is no longer its method's latest on
that case is ``superseded_by`` the one that is.
"""
from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Path
from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session, selectinload


from ... import crud
from ...db import writing
from ...models import Case, LatestScore, Method, Submission
from ...schemas import ErrorResponse, MethodCreate, MethodPublic
from ..deps import MAX_ID, ApiError, CurrentTeam, SessionDep

router = APIRouter(prefix="/methods", tags=["methods"])
MethodIdPath = Annotated[int, Path(description="method id", examples=[1], ge=1, le=MAX_ID)]
HISTORY_LIMIT = 500  # newest first


class CaseScores(BaseModel):
    case_id: str
    suite: str
    submission_id: int = Field(description="the scored submission the leaderboard uses for this case")
    scores: dict[str, dict[str, dict[str, float]]] = Field(description="{region: {metric: {stat: value}}}")


class HistoryItem(BaseModel):
    id: int
    case_id: str
    suite: str
    status: str
    convention: str
    frame: str
    units: str
    runtime_s: float | None
    created_at: datetime
    finished_at: datetime | None
    superseded_by: int | None = Field(None, description="a later scored submission of this method and case "
                                      "that replaced this one on the leaderboard")


class MethodDetail(MethodPublic):
    cases: list[CaseScores] = Field(description="per-case scores where they are visible (public or released)")
    hidden_cases_scored: int = Field(description="cases of unreleased hidden suites this method has scores on")
    history: list[HistoryItem] = Field(description=f"submissions, newest first (at most {HISTORY_LIMIT})")


def method_public(m: Method) -> MethodPublic:
    """A method as the API shows it."""
    return MethodPublic(id=m.id, team=m.team.name, name=m.name, description=m.description, url=m.url,
                        version=m.version, parameters=m.parameters, created_at=m.created_at)


def method_detail(session: Session, method_id: int) -> MethodDetail:
    """A method with its visible per-case scores and its history; ApiError 404 if unknown."""
    m = session.get(Method, method_id)
    if m is None:
        raise ApiError(404, "unknown_method", f"no method {method_id}", "GET /api/v1/methods lists the methods")
    latest = session.execute(select(LatestScore, Case).join(Case, Case.id == LatestScore.case_id)
                             .where(LatestScore.method_id == m.id)
                             .options(selectinload(Case.suite))).all()
    board: dict[int, int] = {}
    cases: dict[str, dict[str, Any]] = {}
    hidden = set()
    for ls, case in latest:
        board[case.id] = ls.submission_id
        if not case.suite.per_case_scores_visible:
            hidden.add(case.id)
            continue
        entry = cases.setdefault(case.case_id, {"case_id": case.case_id, "suite": case.suite.name,
                                                "submission_id": ls.submission_id, "scores": {}})
        entry["scores"].setdefault(ls.region, {})[ls.metric] = {
            k: getattr(ls, k) for k in ("mean", "std", "median", "p95", "max") if getattr(ls, k) is not None}
    subs = session.scalars(select(Submission).where(Submission.method_id == m.id)
                           .options(selectinload(Submission.case).selectinload(Case.suite))
                           .order_by(Submission.id.desc()).limit(HISTORY_LIMIT)).all()
    history = []
    for s in subs:
        newer = getattr(s, "superseded_by", None) or (
            board.get(s.case_id) if s.status == "scored" and board.get(s.case_id, s.id) != s.id else None)
        history.append(HistoryItem(id=s.id, case_id=s.case.case_id, suite=s.case.suite.name, status=s.status,
                                   convention=s.convention, frame=s.frame, units=s.units, runtime_s=s.runtime_s,
                                   created_at=s.created_at, finished_at=s.finished_at, superseded_by=newer))
    return MethodDetail(**method_public(m).model_dump(), cases=[cases[k] for k in sorted(cases)],
                        hidden_cases_scored=len(hidden), history=history)


@router.post("", response_model=MethodPublic, status_code=201, summary="Create a method for the current team",
             responses={401: {"model": ErrorResponse}, 409: {"model": ErrorResponse}})
def create_method(body: MethodCreate, team: CurrentTeam, session: SessionDep):
    """Register a method for the calling team; 409 if the team already has one of that name."""
    writing(session)
    if crud.get_method(session, team, body.name) is not None:
        raise ApiError(409, "method_exists", f"team {team.name} already has a method {body.name!r}",
                       "pick another name, or add a version")
    m = crud.create_method(session, team, **body.model_dump())
    session.commit()
    session.refresh(m)
    return method_public(m)


@router.get("", response_model=list[MethodPublic], summary="All methods of all teams")
def list_methods(session: SessionDep):
    """All methods of all teams, ordered by id."""
    return [method_public(m) for m in session.scalars(
        select(Method).options(selectinload(Method.team)).order_by(Method.id))]


@router.get("/{method_id}", response_model=MethodDetail, responses={404: {"model": ErrorResponse}},
            summary="One method: description, parameters, per-case scores and submission history")
def get_method(method_id: MethodIdPath, session: SessionDep):
    """One method's detail (:class:`MethodDetail`)."""
    return method_detail(session, method_id)
