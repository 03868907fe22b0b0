"""The image's two stages emulated outside Docker (no engine runs here), against the real PostgreSQL and Redis.

The builder stage's COPY set goes into a temporary dir and its ``docker/install.sh ... app`` step installs it into
a fresh venv from PyPI; the runtime stage's COPY set goes beside it. From that copy, ``docker/entrypoint.sh``
migrates a new PostgreSQL database, serves the API, answers its own health check and runs a Celery worker over
Redis db 6 that scores one uploaded field. Skipped without network or services, except under CI, which fails.
"""
from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from tests.test_docker import dockerfile_stages, emulate_copies

NETWORK_ERRORS = ("NewConnectionError", "Failed to establish a new connection", "Temporary failure in name "
                  "resolution", "Network is unreachable", "No route to host", "ConnectTimeoutError")
REDIS_URL = "redis://127.0.0.1:6379/6"


def _unavailable(reason: str):
    (pytest.fail if os.environ.get("CI") else pytest.skip)(reason)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_admin() -> str:
    import psycopg

    for user in ("postgres", "root"):
        try:
            with psycopg.connect(f"postgresql://{user}@127.0.0.1:5432/test", connect_timeout=3):
                return f"postgresql://{user}@127.0.0.1:5432"
        except Exception:  # noqa: BLE001 - try the next user
            continue
    _unavailable("PostgreSQL not reachable on 127.0.0.1:5432")


def _pg_exec(admin: str, sql: str) -> None:
    import psycopg

    with psycopg.connect(f"{admin}/test", autocommit=True) as c:
        c.execute(sql)


@pytest.fixture(scope="module")
def image_dirs(tmp_path_factory):
    """(venv, app dir) as the image holds them: the builder's COPY set and install step, the runtime's COPY set."""
    builder, runtime = dockerfile_stages()[0], dockerfile_stages()[-1]
    root = tmp_path_factory.mktemp("image")
    src = emulate_copies(builder, root / "builder")
    venv = root / "venv"
    mode = next(shlex.split(r) for r in builder["runs"] if "docker/install.sh" in r)[-1]
    run = subprocess.run(["sh", str(src / "docker/install.sh"), str(venv), mode], cwd=src,
                         env={**os.environ, "PY": sys.executable}, capture_output=True, text=True)
    if run.returncode != 0:
        out = run.stdout + run.stderr
        if any(e in out for e in NETWORK_ERRORS) and not os.environ.get("CI"):
            pytest.skip(f"no network for a fresh install: {out[-300:]}")
        pytest.fail(f"docker/install.sh {venv} {mode} failed:\n{out[-3000:]}")
    return venv, emulate_copies(runtime, root / "runtime")


@pytest.fixture
def stack(image_dirs, tmp_path):
    """Entry-point environment: a new PostgreSQL database, Redis db 6 under a fresh queue and key prefix."""
    import redis

    venv, app = image_dirs
    client = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2)
    try:
        client.ping()
    except Exception as exc:  # noqa: BLE001
        _unavailable(f"Redis not reachable at {REDIS_URL}: {exc}")
    admin, db = _pg_admin(), f"physreg_docker_{uuid.uuid4().hex[:10]}"
    tag = f"physreg-docker-{uuid.uuid4().hex[:8]}"
    _pg_exec(admin, f'CREATE DATABASE "{db}"')
    env = {k: v for k, v in os.environ.items() if not k.startswith("PHYSREG_")}
    env.update(PHYSREG_VENV=str(venv), PHYSREG_DATA_DIR=str(tmp_path / "data"), PHYSREG_HOST="127.0.0.1",
               PHYSREG_PORT=str(_free_port()), PHYSREG_DB_WAIT_S="10", PHYSREG_BROKER_URL=REDIS_URL,
               PHYSREG_DATABASE_URL=f"postgresql+psycopg://{admin.split('://')[1]}/{db}",
               PHYSREG_CELERY_QUEUE=tag, PHYSREG_CELERY_KEY_PREFIX=tag + ":")
    procs: list[subprocess.Popen] = []
    try:
        yield {"env": env, "app": app, "procs": procs, "dir": tmp_path}
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
        _pg_exec(admin, f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)')
        for key in client.scan_iter(match=f"*{tag}*"):
            client.delete(key)
        client.close()


def _entry(stack, *args, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(stack["app"] / "docker/entrypoint.sh"), *args], env=stack["env"], cwd=stack["dir"],
                          capture_output=True, text=True, timeout=timeout)


def _start(stack, name: str, *args) -> subprocess.Popen:
    with open(stack["dir"] / f"{name}.log", "ab") as log:
        p = subprocess.Popen([str(stack["app"] / "docker/entrypoint.sh"), name, *args], env=stack["env"],
                             cwd=stack["dir"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    stack["procs"].append(p)
    return p


def _until(predicate, proc: subprocess.Popen, stack, name: str, timeout: float = 180.0):
    """The first truthy ``predicate()``, polled while ``proc`` lives (a bounded wait, not a speed assertion)."""
    def tail() -> str:
        return (stack["dir"] / f"{name}.log").read_text()[-3000:]
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        assert proc.poll() is None, f"{name} exited {proc.returncode}:\n{tail()}"
        value = predicate()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"{name}: not reached in {timeout} s:\n{tail()}")


def _get(stack, path: str):
    import httpx

    try:
        return httpx.get(f"http://127.0.0.1:{stack['env']['PHYSREG_PORT']}{path}", timeout=5)
    except httpx.TransportError:
        return None


def _migrate_twice(stack, engine) -> None:
    """migrate is idempotent (compose runs it on every `up`) and leaves the database at the migrations' head."""
    from alembic.script import ScriptDirectory
    from sqlalchemy import inspect, text

    from service.db import alembic_config

    for _ in range(2):
        run = _entry(stack, "migrate")
        assert run.returncode == 0, run.stderr[-3000:]
    head = ScriptDirectory.from_config(alembic_config(stack["env"]["PHYSREG_DATABASE_URL"])).get_current_head()
    with engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar() == head
        assert {"submissions", "scores", "cases"} <= set(inspect(c).get_table_names())


def _serve(stack) -> subprocess.Popen:
    """api answers /healthz and /readyz 200 (database, broker, data dir), and the HEALTHCHECK command agrees."""
    run = _entry(stack, "healthcheck", timeout=30)
    assert run.returncode != 0 and "unhealthy" in run.stderr  # nothing listens yet
    api = _start(stack, "api", "--no-demo")
    _until(lambda: _get(stack, "/healthz"), api, stack, "api")
    assert _get(stack, "/healthz").status_code == 200
    ready = _get(stack, "/readyz")
    assert ready.status_code == 200, ready.text
    assert ready.json()["checks"] == {"database": "ok", "broker": "ok", "data_dir": "ok"}
    assert _entry(stack, "healthcheck", timeout=30).returncode == 0
    guide = _get(stack, "/howto")  # docs/ is in the runtime's COPY set: the guide is served from the image
    assert guide.status_code == 200 and "How to submit" in guide.text, guide.text[:300]
    return api


@pytest.mark.postgres
@pytest.mark.redis
def test_entrypoints_in_a_fresh_venv_migrate_serve_and_score_on_postgres_and_redis(stack):
    import httpx
    import numpy as np
    from sqlalchemy import create_engine, text

    from tests.factories import truth_inverse, write_case

    env = stack["env"]
    where = subprocess.run([f"{env['PHYSREG_VENV']}/bin/python", "-c", "import service; print(service.__file__)"],
                           capture_output=True, text=True, cwd=stack["dir"], check=True).stdout
    assert where.startswith(env["PHYSREG_VENV"])  # installed into the venv, not an editable link to the source
    engine = create_engine(env["PHYSREG_DATABASE_URL"])
    try:
        _migrate_twice(stack, engine)
        case = write_case(Path(env["PHYSREG_DATA_DIR"]), "affine-1", suite="docker")
        api = _serve(stack)
        run = _entry(stack, "physreg", "admin", "create-team", "docker-lab")
        assert run.returncode == 0, run.stderr
        token = run.stdout.strip().splitlines()[-1]

        worker = _start(stack, "worker")
        buf = stack["dir"] / "inverse.npy"
        np.save(buf, truth_inverse(case))
        r = httpx.post(f"http://127.0.0.1:{env['PHYSREG_PORT']}/api/v1/cases/affine-1/submissions",
                       headers={"Authorization": f"Bearer {token}"}, files={"field": ("inverse.npy", buf.read_bytes())},
                       data={"method": "truth-inverse", "convention": "inverse"}, timeout=30)
        assert r.status_code == 202, r.text
        sid = r.json()["id"]

        def finished():
            s = _get(stack, f"/api/v1/submissions/{sid}")
            return s is not None and s.json()["status"] in ("scored", "failed") and s.json()
        assert _until(finished, worker, stack, "worker")["status"] == "scored"
        with engine.connect() as c:
            scorer, attempts = c.execute(text("SELECT scorer, attempts FROM submissions WHERE id = :i"),
                                         {"i": sid}).one()
            eps = c.execute(text("SELECT mean FROM scores WHERE submission_id = :i AND region = 'domain' "
                                 "AND metric = 'eps_abs'"), {"i": sid}).scalar()
            stats = c.execute(text("SELECT stats FROM cases WHERE case_id = 'affine-1'")).scalar()
        assert scorer.split(":")[1] == str(worker.pid) and attempts == 1  # the worker scored it, once; not the API
        # the truth's own inverse scores the floor the API computed from the bundle when it registered the case
        floor = (json.loads(stats) if isinstance(stats, str) else stats)["truth_self_score"]["domain"]["mean"]
        assert eps == pytest.approx(floor, abs=1e-6)
        assert api.poll() is None
    finally:
        engine.dispose()
