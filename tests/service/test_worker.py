"""The embedded worker inside the real app: uploads get scored; a restart loses nothing."""
from datetime import timedelta

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.models import Submission, utcnow
from solver.fields import norm
from solver.bundle import read_bundle

from tests.factories import Api, add_submission, make_settings, new_team, register, truth_inverse, wait_for, write_case


@pytest.fixture
def world(fresh_db, data_dir):
    url, factory = fresh_db
    settings = make_settings(data_dir, url, embedded_worker=True, sweep_interval_s=0.2, embedded_mode="thread")
    path = write_case(data_dir)
    register(factory, path)
    return settings, factory, path


def _scored(client, sid):
    body = client.get(f"/api/v1/submissions/{sid}").json()
    return body if body["status"] in ("scored", "failed") else None


@pytest.mark.parametrize("mode", ["process", "thread"])
def test_upload_is_scored_by_the_embedded_worker(world, mode):
    settings, factory, path = world
    settings.embedded_mode = mode
    with TestClient(create_app(settings, session_factory=factory)) as client:
        assert client.get("/healthz").json()["worker"] == "embedded"
        api = Api(client, new_team(factory), settings, factory)
        exact = api.upload("affine-1", truth_inverse(path), method="exact").json()["id"]
        zero = api.upload("affine-1", np.zeros_like(truth_inverse(path)), method="zero").json()["id"]
        se, sz = wait_for(lambda: _scored(client, exact)), wait_for(lambda: _scored(client, zero))
        self_score = client.get("/api/v1/cases/affine-1").json()["truth_self_score"]
    assert se["status"] == sz["status"] == "scored"
    assert se["scores"]["prostate"]["eps_abs"]["mean"] == pytest.approx(self_score["prostate"]["mean"], abs=1e-6)
    b = read_bundle(path)
    u = norm(b.forward.astype(np.float64))[b.valid]
    assert sz["scores"]["domain"]["eps_abs"]["mean"] == pytest.approx(u.mean(), rel=1e-6)
    assert sz["scores"]["domain"]["eps_rel_robust"]["mean"] == pytest.approx(1.0, rel=1e-6)


def test_restart_requeues_expired_leases_and_queued_rows(world):
    settings, factory, path = world
    stuck = add_submission(factory, settings, "affine-1", truth_inverse(path), method="stuck", status="scoring",
                           attempts=1, started_at=utcnow() - timedelta(hours=1),
                           lease_expires_at=utcnow() - timedelta(minutes=1))
    waiting = add_submission(factory, settings, "affine-1", np.zeros_like(truth_inverse(path)), method="waiting")
    live = add_submission(factory, settings, "affine-1", truth_inverse(path) + 1.0, method="live", status="scoring",
                          attempts=1, lease_expires_at=utcnow() + timedelta(hours=1))
    with TestClient(create_app(settings, session_factory=factory)) as client:
        a, b = wait_for(lambda: _scored(client, stuck)), wait_for(lambda: _scored(client, waiting))
        assert a["status"] == b["status"] == "scored" and a["attempts"] == 2 and b["attempts"] == 1
        assert client.get(f"/api/v1/submissions/{live}").json()["status"] == "scoring"  # its lease is still live
    with factory() as s:
        assert s.get(Submission, stuck).lease_expires_at is None
