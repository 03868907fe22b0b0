"""Dependencies: DB session, settings, the current team (Bearer token) and the admin token."""
from __future__ import annotations

import hmac
from typing import Annotated, Iterator

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session, sessionmaker

from .. import crud
from ..config import Settings
from ..models import Team

bearer = HTTPBearer(auto_error=False, description="API token from `physreg admin create-team NAME`")


# async: FastAPI runs these inline instead of hopping to the thread pool for an attribute lookup.
async def get_settings(request: Request) -> Settings:
    """The app's :class:`Settings` (dependency)."""
    return request.app.state.settings


async def get_session_factory(request: Request) -> sessionmaker[Session]:
    """The app's session factory (dependency), for routes that open short sessions of their own."""
    return request.app.state.session_factory


def get_db(request: Request) -> Iterator[Session]:
    """One database session per request (dependency), closed after the response."""
    with request.app.state.session_factory() as session:
        yield session


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionFactoryDep = Annotated[sessionmaker, Depends(get_session_factory)]
SessionDep = Annotated[Session, Depends(get_db)]


class ApiError(HTTPException):
    """An HTTP error rendered as ``{"error": {"code", "message", "hint"}}``."""

    def __init__(self, status: int, code: str, message: str, hint: str = "", headers: dict | None = None):
        super().__init__(status_code=status, detail=message, headers=headers)
        self.code, self.message, self.hint = code, message, hint


def _unauthorized(message: str) -> ApiError:
    return ApiError(401, "unauthorized", message, "send the header Authorization: Bearer <token> "
                    "(physreg admin create-team NAME prints one)", headers={"WWW-Authenticate": "Bearer"})


def get_current_team(factory: SessionFactoryDep,
                     cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> Team:
    """The team whose bearer token the request carries; 401 if missing or unknown."""
    if cred is None or cred.scheme.lower() != "bearer" or not cred.credentials:
        raise _unauthorized("missing API token")
    with factory() as session:  # a short session of its own: closed before the endpoint runs
        team = crud.authenticate(session, cred.credentials)
    if team is None:
        raise _unauthorized("invalid API token")
    return team


CurrentTeam = Annotated[Team, Depends(get_current_team)]


def require_admin(settings: SettingsDep,
                  cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
    """Check the admin bearer token (constant-time); 404 if admin routes are disabled, 401 if wrong."""
    if not settings.admin_token:
        raise ApiError(404, "not_found", "admin routes are disabled", "set PHYSREG_ADMIN_TOKEN, or use `physreg admin`")
    given = cred.credentials if cred is not None else ""
    if not hmac.compare_digest(given.encode(), settings.admin_token.encode()):
        raise _unauthorized("admin token required")


AdminDep = Annotated[None, Depends(require_admin)]

# Path parameters with examples for the OpenAPI docs.
CaseIdPath = Annotated[str, Path(description="case id (unique across suites)", examples=["pelvis-v1-001"])]
SuitePath = Annotated[str, Path(description="suite name", examples=["pelvis-v1"])]
FileNamePath = Annotated[str, Path(description="file to download", examples=["deformed.nii.gz"])]
# ids are 32-bit integer columns (PostgreSQL INTEGER); a larger id is a 422, not a database error
MAX_ID = 2**31 - 1
SubmissionIdPath = Annotated[int, Path(description="submission id", examples=[42], ge=1, le=MAX_ID)]
