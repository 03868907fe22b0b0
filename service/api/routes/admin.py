"""Admin routes, enabled only when PHYSREG_ADMIN_TOKEN is set (the CLI `physreg admin` always works)."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from ... import crud
from ...db import writing
from ...schemas import ErrorResponse, SuitePublic, SuiteRelease, TeamCreate, TeamCreated
from ..deps import AdminDep, ApiError, SessionDep, SettingsDep, SuitePath
from .suites import suite_public

router = APIRouter(prefix="/admin", tags=["admin"], responses={401: {"model": ErrorResponse},
                                                               404: {"model": ErrorResponse}})


def _create_team(session, settings, name: str) -> TeamCreated:
    from ...admin import database_label

    writing(session)
    team, token = crud.create_team(session, name)  # validates the name (service.names); 409 if it exists
    session.commit()
    return TeamCreated(team=team.name, token=token, database=database_label(settings.database_url))


@router.post("/teams", response_model=TeamCreated, status_code=201,
             summary="Create a team (JSON body {\"name\": ...}); its token is shown once",
             responses={409: {"model": ErrorResponse}, 422: {"model": ErrorResponse}})
def create_team_from_body(body: TeamCreate, _: AdminDep, session: SessionDep, settings: SettingsDep):
    """Create a team named in the JSON body; returns its token (shown once)."""
    return _create_team(session, settings, body.name)


@router.post("/teams/{name}", response_model=TeamCreated, status_code=201, summary="Create a team; token shown once",
             responses={409: {"model": ErrorResponse}, 422: {"model": ErrorResponse}})
def create_team(name: Annotated[str, Path(min_length=1, max_length=100, examples=["mylab"])], _: AdminDep,
                session: SessionDep, settings: SettingsDep):
    """Create a team named in the path; returns its token (shown once)."""
    return _create_team(session, settings, name)


@router.post("/suites/{suite}/release", response_model=SuitePublic, summary="Release (or hide) per-case scores")
def release_suite(suite: SuitePath, body: SuiteRelease, _: AdminDep, session: SessionDep):
    """Release (or withhold) a suite's per-case scores; 404 for an unknown suite."""
    writing(session)
    s = crud.get_suite(session, suite)
    if s is None:
        raise ApiError(404, "unknown_suite", f"no suite named {suite!r}", "")
    crud.set_release(session, s, body.released)  # a generation change: every process's caches refuse old entries
    session.commit()
    return SuitePublic(**suite_public(s))
