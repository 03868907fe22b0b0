"""`physreg submit` end to end: a real `physreg serve` subprocess, a token from `physreg admin`,
uploads over HTTP through the participant client."""
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from solver.bundle import BundleReader, write_bundle
from tests.solver.test_bundle_scoring import affine_case

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(env, *args, check=True):
    return subprocess.run([sys.executable, "-m", "physreg", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120, check=check)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    case = affine_case("client-1")
    case.suite = "clienttest"
    case.scene = {"suite": "clienttest", "case_id": "client-1", "split": "train", "visibility": "public",
                  "load": {"kind": "surface", "scale": 1.0}}
    bundle = write_bundle(data / "cases" / "clienttest" / "client-1.h5", case)
    port = _free_port()
    env = {**os.environ, "PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{data}/physreg.db",
           "PHYSREG_BROKER_URL": "", "PHYSREG_EMBEDDED_MODE": "thread"}
    proc = subprocess.Popen([sys.executable, "-m", "physreg", "serve", "--no-demo", "--port", str(port)],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        t_end = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None, "physreg serve exited"
            assert time.monotonic() < t_end, "physreg serve never answered /healthz"
            time.sleep(0.2)
        out = _cli(env, "admin", "create-team", "clientlab").stdout
        token = re.search(r"prb_\S+", out).group(0)
        yield {"url": url, "env": env, "token": token, "bundle": bundle, "tmp": data}
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_submit_exact_inverse_scores_the_recorded_floor(server, tmp_path):
    with BundleReader(server["bundle"]) as b:
        inverse = b.array("truth/inverse")
        floor = b.stats.get("truth_self_score")
    field = tmp_path / "inverse.npy"
    np.save(field, inverse)
    r = _cli(server["env"], "submit", "--url", server["url"], "--token", server["token"], "--case", "client-1",
             "--method", "exact", "--field", str(field), "--runtime-s", "2.5", "--wait", "--json")
    body = json.loads(r.stdout)
    assert body["status"] == "scored"
    assert body["scores"]["domain"]["eps_abs"]["max"] < 1e-4  # analytic affine case: exact to float32
    case = httpx.get(server["url"] + "/api/v1/cases/client-1").json()
    expected = case["truth_self_score"] if floor is None else floor
    assert body["scores"]["prostate"]["eps_abs"]["mean"] == pytest.approx(expected["prostate"]["mean"], abs=1e-6)


def test_submit_reports_the_servers_error_and_exits_non_zero(server, tmp_path):
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((3, 4, 5, 3), np.float32))
    r = _cli(server["env"], "submit", "--url", server["url"], "--token", server["token"], "--case", "client-1",
             "--method", "m", "--field", str(bad), check=False)
    assert r.returncode == 1
    assert "wrong_grid" in r.stderr and "expected" in r.stderr
    r = _cli(server["env"], "submit", "--url", server["url"], "--token", "prb_nope_nope", "--case", "client-1",
             "--method", "m", "--field", str(bad), check=False)
    assert r.returncode == 1 and "401" in r.stderr
    env = {k: v for k, v in server["env"].items() if k != "PHYSREG_TOKEN"}
    r = _cli(env, "submit", "--url", server["url"], "--case", "client-1", "--method", "m", "--field", str(bad),
             check=False)
    assert r.returncode == 2 and "PHYSREG_TOKEN" in r.stderr
