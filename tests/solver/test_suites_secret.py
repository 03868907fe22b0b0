"""The hidden split is keyed by a secret only the server holds, and nothing reveals it.

A tiny suite (one anatomy per split, exp1 + exp2, pelvis-quick voxels on a smaller ROI, one
mesh level) is built for real; the service is the real app on a migrated SQLite database.
"""
import gzip
import json
import logging

import numpy as np
import pytest

from solver import suites
from solver.bundle import SECRET_ATTR, BundleReader, read_suite_secret
from solver.scene import GridSpec, MeshSettings

TINY = suites.SuiteSpec(grid=GridSpec(size=(40, 30, 36), spacing=(4.0, 4.0, 4.0)),
                        mesh=MeshSettings(coarse_voxels=4, levels=[1.0], select_level=False),
                        n_train=1, n_test=1, ladder=())


# exp1 as the parametric surface load, not the day-2 match: these tests are about the secret, not the load kind.
# (A drawn hidden anatomy on this small ROI once held a tet of matched surface nodes only, which every match draw
# folded, and its build failed; such nodes are now released, tests/solver/test_mesh.py::*release*.)
NO_MATCH = ("solver.load_draws.match_available", lambda: False)


@pytest.fixture(autouse=True)
def tiny_suite(monkeypatch):
    monkeypatch.setitem(suites.SUITES, "tiny", TINY)
    monkeypatch.setattr(*NO_MATCH)
    monkeypatch.delenv(suites.SECRET_ENV, raising=False)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(out dir, build result, log text) of the tiny suite built with a freshly drawn secret."""
    mp = pytest.MonkeyPatch()
    mp.setitem(suites.SUITES, "tiny", TINY)
    mp.setattr(*NO_MATCH)
    mp.delenv(suites.SECRET_ENV, raising=False)
    out = tmp_path_factory.mktemp("cases")
    records = []
    handler = logging.Handler(logging.DEBUG)
    handler.emit = lambda r: records.append(r.getMessage())
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    try:
        res = suites.build_suite("tiny", out, progress=False)
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        mp.undo()
    assert not res["failed"] and len(res["built"]) == 4 and res["secret_source"] == "drawn"
    return out, res, "\n".join(records)


def _arrays(out, suite):
    got = {}
    for p in sorted((out / suite).glob("*.h5")):
        with BundleReader(p) as b:
            got[b.case_id] = {k: b.array(k) for k in ("truth/forward", "reference/image", "reference/labels")}
    return got


def _secret(out):
    found = {read_suite_secret(p) for p in (out / "tiny-test").glob("*.h5")}
    assert len(found) == 1
    return found.pop()


def test_only_hidden_bundles_carry_the_secret(built):
    out, _, _ = built
    secret = _secret(out)
    assert len(secret) == 64 and int(secret, 16) >= 0  # secrets.token_hex(32)
    assert all(read_suite_secret(p) is None for p in (out / "tiny").glob("*.h5"))
    for p in (out / "tiny-test").glob("*.h5"):
        with BundleReader(p) as b:
            assert secret not in json.dumps(b.scene) and secret not in json.dumps(b.stats)
            assert SECRET_ATTR not in json.dumps(b.scene)
            assert secret not in b.case_id and str(b.scene["anatomy"]["seed"]) not in b.case_id
            # stats go into the service's database: they name no derived seed either
            for seed in (b.scene["anatomy"]["seed"], b.scene["seed"]):
                assert str(seed) not in json.dumps(b.stats)


def test_rebuild_without_the_secret_gives_other_hidden_cases(built, tmp_path):
    out, _, _ = built
    res = suites.build_suite("tiny", tmp_path, progress=False)
    assert res["secret_source"] == "drawn" and _secret(tmp_path) != _secret(out)
    a, b = _arrays(out, "tiny-test"), _arrays(tmp_path, "tiny-test")
    assert a.keys() == b.keys() and len(a) == 2  # same case ids: they carry no seed
    for cid in a:
        du = np.abs(a[cid]["truth/forward"] - b[cid]["truth/forward"]).max()
        assert du > 0.1, cid
        assert not np.array_equal(a[cid]["reference/image"], b[cid]["reference/image"]), cid
    # the public split is reproducible from the public code, bit for bit
    pa, pb = _arrays(out, "tiny"), _arrays(tmp_path, "tiny")
    for cid in pa:
        for k in pa[cid]:
            assert np.array_equal(pa[cid][k], pb[cid][k]), (cid, k)


def test_public_only_builds_the_full_builds_public_cases_and_no_hidden_split(built, tmp_path):
    out, full, _ = built
    res = suites.build_suite("tiny", tmp_path, progress=False, public_only=True)
    assert not res["failed"] and [b["case_id"] for b in res["built"]] == \
        [b["case_id"] for b in full["built"] if b["case_id"].startswith("tiny-c")]
    assert res["suites"] == ["tiny"] and res["secret_source"].startswith("not built")
    assert not (tmp_path / "tiny-test").exists()
    pa, pb = _arrays(out, "tiny"), _arrays(tmp_path, "tiny")
    assert pa.keys() == pb.keys() and len(pa) == 2
    for cid in pa:
        for k in pa[cid]:
            assert np.array_equal(pa[cid][k], pb[cid][k]), (cid, k)
    with open(next((tmp_path / "tiny").glob("*.h5")), "rb") as f:
        assert b"suite_secret" not in f.read()


def test_force_rebuild_reuses_the_stored_secret(built, tmp_path):
    out, _, _ = built
    import shutil
    shutil.copytree(out / "tiny-test", tmp_path / "tiny-test")
    before = _arrays(tmp_path, "tiny-test")
    res = suites.build_suite("tiny", tmp_path, force=True, progress=False)
    assert res["secret_source"] == "existing bundles" and _secret(tmp_path) == _secret(out)
    after = _arrays(tmp_path, "tiny-test")
    for cid in before:
        for k in before[cid]:
            assert np.array_equal(before[cid][k], after[cid][k]), (cid, k)


def test_environment_secret_and_its_conflicts(built, monkeypatch):
    out, _, _ = built
    secret = _secret(out)
    hidden = out / "tiny-test"
    monkeypatch.setenv(suites.SECRET_ENV, secret)
    assert suites.resolve_secret(hidden, force=False) == (secret, "environment")
    recorded = {BundleReader(p).scene["case_id"]: BundleReader(p).scene for p in hidden.glob("*.h5")}
    for sc in suites.split_scenes("tiny", "test", secret):  # the same scenes, hence the same cases
        draw = recorded[sc.case_id]["tags"]["draw"]      # > 0: its load was drawn again (independence)
        assert (sc if draw == 0 else suites.redrawn(sc, draw, secret)).resolved() == recorded[sc.case_id]
    monkeypatch.setenv(suites.SECRET_ENV, "another")
    with pytest.raises(suites.SuiteSecretError, match="differs") as e:
        suites.resolve_secret(hidden, force=False)
    assert secret not in str(e.value) and "another" not in str(e.value)
    assert suites.resolve_secret(hidden, force=True) == ("another", "environment")


def test_hidden_seeds_depend_on_the_secret_only():
    a = suites.split_scenes("tiny", "test", "s1")
    b = suites.split_scenes("tiny", "test", "s2")
    assert [s.case_id for s in a] == [s.case_id for s in b]
    assert all(x.anatomy.seed != y.anatomy.seed and x.seed != y.seed and x.load != y.load for x, y in zip(a, b))
    assert [s.resolved() for s in a] == [s.resolved() for s in suites.split_scenes("tiny", "test", "s1")]
    # without a secret, even the listing of the hidden split is not reproducible
    c, d = suites.suite_scenes("tiny")[2:], suites.suite_scenes("tiny")[2:]
    assert [s.anatomy.seed for s in c] != [s.anatomy.seed for s in d]
    public = suites.split_scenes("tiny", "train")
    assert {s.anatomy.seed for s in public}.isdisjoint({s.anatomy.seed for s in a})


def test_secret_is_not_logged_or_printed(built, tmp_path, capsys):
    out, res, log_text = built
    secret = _secret(out)
    assert "secret drawn" in log_text and secret not in log_text
    assert secret not in json.dumps(res)
    import argparse
    rc = suites.build_suite_command(argparse.Namespace(name="tiny", out=str(out), force=False, json=True))
    assert rc == 0 and secret not in capsys.readouterr().out


def _hidden_values(out) -> list[str]:
    """The secret and every seed derived from it, as they would appear in text."""
    vals = [_secret(out)]
    for p in (out / "tiny-test").glob("*.h5"):
        sc = BundleReader(p).scene
        vals += [str(sc["anatomy"]["seed"]), str(sc["seed"])]
    return vals


def test_no_route_or_exported_file_reveals_the_secret(built, tmp_path):
    from fastapi.testclient import TestClient

    from service import crud
    from service.app import create_app
    from service.config import Settings
    from service.db import make_engine, make_session_factory, migrate

    out, _, _ = built
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    migrate(url)
    engine = make_engine(url)
    factory = make_session_factory(engine)
    with factory() as s:
        for p in crud.bundle_paths(out):
            crud.register_bundle(s, p)
        s.commit()
    settings = Settings(data_dir=tmp_path / "data", database_url=url, embedded_worker=False, broker_url="",
                        admin_token=None, cors_origins=[])
    secrets_ = _hidden_values(out)
    bodies = {}
    with TestClient(create_app(settings, session_factory=factory)) as client:
        paths = ["/healthz", "/", "/openapi.json", "/api/v1/suites", "/api/v1/cases", "/api/v1/methods"]
        for suite in ("tiny", "tiny-test"):
            paths += [f"/api/v1/suites/{suite}", f"/api/v1/cases?suite={suite}", f"/leaderboard/{suite}",
                      f"/api/v1/leaderboard?suite={suite}", f"/api/v1/leaderboard?suite={suite}&format=csv"]
        cases = client.get("/api/v1/cases").json()
        assert {c["suite"] for c in cases} == {"tiny", "tiny-test"}
        for c in cases:
            paths.append(f"/api/v1/cases/{c['case_id']}")
            paths += list(c["files"].values())
        for path in paths:
            r = client.get(path)
            assert r.status_code == 200, (path, r.status_code)
            body = r.content
            if path.endswith(".nii.gz"):
                body = gzip.decompress(body)  # the NIfTI header and data, not the compressed stream
            bodies[path] = body
    engine.dispose()
    assert any(p.endswith("/files/reference.nii.gz") and "tiny-test" in p for p in bodies)
    for path, body in bodies.items():
        for v in secrets_:
            assert v.encode() not in body, (path, v[:6])
