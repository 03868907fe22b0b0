"""/readyz, /metrics, request ids and JSON logs, on the real app and both databases."""
from __future__ import annotations

import asyncio
import json
import logging
from datetime import timedelta

import httpx
import numpy as np
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service.app import create_app
from service.models import Submission
from service.observability import ContextFilter, JsonFormatter, RequestIdMiddleware, submission_id

from tests.factories import add_submission, make_settings, register, write_case


def test_readyz_ok_then_names_each_dependency_that_is_down(api, data_dir, db, tmp_path):
    r = api.client.get("/readyz")
    assert r.status_code == 200 and r.json()["checks"] == {"database": "ok", "data_dir": "ok"}
    assert r.json()["status"] == "ready" and r.json()["outbox"]["pending"] == 0
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    bad = make_settings(not_a_dir / "data", api.settings.database_url, broker_url="redis://127.0.0.1:1/0")
    with TestClient(create_app(bad, session_factory=db)) as client:
        r = client.get("/readyz")
    assert r.status_code == 503
    checks = r.json()["checks"]
    assert checks["database"] == "ok"
    assert checks["broker"].startswith("unreachable") and checks["data_dir"].startswith("not writable")
    assert str(tmp_path) not in r.text  # no server path in the answer


def test_readyz_with_the_real_redis(api, db):
    s = make_settings(api.settings.data_dir, api.settings.database_url, broker_url="redis://127.0.0.1:6379/0")
    with TestClient(create_app(s, session_factory=db)) as client:
        r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["checks"]["broker"] == "ok"


def _metrics(client) -> dict:
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    out = {}
    for fam in text_string_to_metric_families(r.text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_metrics_count_what_the_database_holds(api, data_dir):
    register(api.factory, write_case(data_dir, "m-1", "msuite"))
    zero = np.zeros((1, 1, 1, 3))
    ids = [add_submission(api.factory, api.settings, "m-1", zero, method=f"m{i}", status=st)
           for i, st in enumerate(["queued", "queued", "scoring", "failed", "scored", "scored"])]
    with api.factory() as s:
        for sid, secs in zip(ids[-2:], (0.3, 4.0)):
            sub = s.get(Submission, sid)
            sub.started_at = sub.created_at
            sub.finished_at = sub.created_at + timedelta(seconds=secs)
        s.commit()
    m = _metrics(api.client)
    assert m[("physreg_submissions", (("status", "queued"),))] == 2
    assert m[("physreg_submissions", (("status", "scoring"),))] == 1
    assert m[("physreg_submissions", (("status", "failed"),))] == 1
    assert m[("physreg_queue_depth", ())] == 3
    assert m[("physreg_cases", (("suite", "msuite"),))] == 1
    assert m[("physreg_scoring_seconds_count", ())] == 2
    assert m[("physreg_scoring_seconds_bucket", (("le", "0.5"),))] == 1
    assert m[("physreg_scoring_seconds_bucket", (("le", "5.0"),))] == 2
    assert abs(m[("physreg_scoring_seconds_sum", ())] - 4.3) < 1e-6


def test_request_id_is_echoed_or_made():
    async def app(scope, receive, send):
        logging.getLogger("probe").warning("inside the request")
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    handler.addFilter(ContextFilter())
    logging.getLogger("probe").addHandler(handler)
    try:
        async def run():
            transport = httpx.ASGITransport(app=RequestIdMiddleware(app))
            async with httpx.AsyncClient(transport=transport, base_url="http://t") as c:
                a = await c.get("/", headers={"X-Request-ID": "abc-123"})
                b = await c.get("/", headers={"X-Request-ID": "bad id\r\nx"})
                return a, b
        a, b = asyncio.run(run())
    finally:
        logging.getLogger("probe").removeHandler(handler)
    assert a.headers["x-request-id"] == "abc-123"
    assert b.headers["x-request-id"] != "bad id\r\nx" and len(b.headers["x-request-id"]) == 16
    assert [r.request_id for r in records] == ["abc-123", b.headers["x-request-id"]]


def test_json_log_line_carries_the_ids():
    rec = logging.LogRecord("service.scoring", logging.INFO, __file__, 1, "scored %s", (7,), None)
    token = submission_id.set(7)
    try:
        ContextFilter().filter(rec)
    finally:
        submission_id.reset(token)
    line = json.loads(JsonFormatter().format(rec))
    assert line["message"] == "scored 7" and line["submission_id"] == 7 and line["level"] == "INFO"
    assert line["time"].endswith("+00:00")


def test_readyz_reports_an_unreachable_database(tmp_path):
    s = make_settings(tmp_path, "postgresql+psycopg://nobody@127.0.0.1:1/none?connect_timeout=1")
    with TestClient(create_app(s)) as client:
        r = client.get("/readyz")
    assert r.status_code == 503 and r.json()["checks"]["database"].startswith("unreachable")
