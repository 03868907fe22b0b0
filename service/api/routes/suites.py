from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import select
from sqlalchemy.orm import selectinload

from ... import crud
from ...models import Suite
from ...schemas import CaseSummary, ErrorResponse, SuiteDetail, SuitePublic
from ..deps import ApiError, SessionDep, SuitePath
from .cases import truth_public

router = APIRouter(prefix="/suites", tags=["suites"])


def suite_public(s: Suite) -> dict:
    """A suite as the API shows it: counts, splits and load kinds of its cases."""
    return dict(name=s.name, description=s.description, visibility=s.visibility, released=s.released,
                n_cases=len(s.cases), splits=sorted({c.split for c in s.cases}),
                load_kinds=sorted({c.load_kind for c in s.cases if c.load_kind}))


@router.get("", response_model=list[SuitePublic], summary="All suites, with their number of cases")
def list_suites(session: SessionDep):
    """All suites, ordered by name."""
    suites = session.scalars(select(Suite).options(selectinload(Suite.cases)).order_by(Suite.name))
    return [SuitePublic(**suite_public(s)) for s in suites]


@router.get("/{suite}", response_model=SuiteDetail, responses={404: {"model": ErrorResponse}},
            summary="One suite and its cases")
def get_suite(suite: SuitePath, session: SessionDep):
    """One suite with a summary of each of its cases; 404 if unknown."""
    s = crud.get_suite(session, suite)
    if s is None:
        raise ApiError(404, "unknown_suite", f"no suite named {suite!r}", "GET /api/v1/suites lists them")
    cases = [CaseSummary(case_id=c.case_id, split=c.split, load_kind=c.load_kind, load_scale=c.load_scale,
                         magnitude_mm=c.magnitude_mm if truth_public(c) else None, url=f"/api/v1/cases/{c.case_id}")
             for c in sorted(s.cases, key=lambda c: c.case_id)]
    return SuiteDetail(**suite_public(s), cases=cases)
