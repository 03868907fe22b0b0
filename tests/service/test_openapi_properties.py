"""Property tests over every operation of the OpenAPI schema (schemathesis + hypothesis): no input that
the schema admits, or that it does not, makes the service answer 5xx; every client error is JSON.

The app runs on SQLite with a registered public and hidden case, a team token and an admin token, so
authenticated routes are exercised past their authentication too.
"""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings as hsettings
from schemathesis.checks import not_a_server_error

from service.app import create_app
from service.db import make_engine, make_session_factory, migrate

from tests.factories import make_settings, new_team, register, write_case

ADMIN = "admin-secret-for-tests"


def _build_app():
    """The app over a fresh SQLite database in a temporary folder (schemathesis needs it at import time)."""
    data = Path(tempfile.mkdtemp(prefix="physreg-props-"))
    url = f"sqlite:///{data / 'physreg.db'}"
    migrate(url)
    factory = make_session_factory(make_engine(url))
    register(factory, write_case(data, "pub-1", "pub"))
    register(factory, write_case(data, "hid-1", "hid", visibility="hidden"))
    token = new_team(factory)
    app = create_app(make_settings(data, url, admin_token=ADMIN, submissions_per_day=0, team_submissions_per_day=0),
                     session_factory=factory)
    return app, token, data


APP, TOKEN, DATA = _build_app()
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def _cleanup():
    yield
    shutil.rmtree(DATA, ignore_errors=True)


@schema.parametrize()
@hsettings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_error_on_any_operation(case):
    auth = ADMIN if case.path.startswith("/api/v1/admin") else TOKEN
    response = case.call(headers={"Authorization": f"Bearer {auth}"})
    case.validate_response(response, checks=[not_a_server_error])
    if 400 <= response.status_code < 500 and response.status_code != 405:
        body = json.loads(response.content)
        assert set(body["error"]) >= {"code", "message", "hint"}, body
