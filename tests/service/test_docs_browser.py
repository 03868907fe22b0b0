"""/docs in a real headless Chromium with every host but loopback unresolvable: the API docs render offline.

Swagger UI builds the operation list in JavaScript, so the endpoint paths appear in the DOM only if
its bundle loaded from the server itself and ran.
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[2]
BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def _browser() -> str:
    for b in BROWSERS:
        if path := shutil.which(b):
            return path
    if os.environ.get("CI"):
        pytest.fail("no headless Chromium (apt-get install chromium); .ci/run installs it")
    pytest.skip("no headless Chromium (apt-get install chromium)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    data = tmp_path_factory.mktemp("docsdata")
    port = _free_port()
    env = {**os.environ, "PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{data}/physreg.db",
           "PHYSREG_BROKER_URL": ""}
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
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _rendered_dom(url: str, tmp_path: Path) -> str:
    cmd = [_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
           f"--user-data-dir={tmp_path / 'profile'}",
           # offline: every name but the loopback server fails to resolve, as on a machine without internet
           "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
           "--virtual-time-budget=15000", "--dump-dom", url]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_swagger_ui_renders_without_internet(live_server, tmp_path):
    raw = httpx.get(live_server + "/docs").text
    assert "cdn" not in raw.lower() and "/api/v1/leaderboard" not in raw  # the paths come from JS, not HTML
    dom = _rendered_dom(live_server + "/docs", tmp_path)
    assert "/api/v1/leaderboard" in dom and "/api/v1/cases/{case_id}/submissions" in dom
    assert 'class="opblock' in dom  # Swagger UI's operation blocks


def test_the_check_fails_when_the_ui_cannot_load(live_server, tmp_path):
    """Negative control: a page whose script never loads shows no operations in the same check."""
    page = tmp_path / "broken.html"
    page.write_text('<div id="swagger-ui"></div><script src="https://cdn.invalid/swagger-ui-bundle.js"></script>')
    dom = _rendered_dom(page.as_uri(), tmp_path)
    assert "/api/v1/leaderboard" not in dom and 'class="opblock' not in dom
