"""A live ``physreg serve`` and a headless Chromium (Debian's, driven by Playwright) for the page tests.

Every request to a host other than the loopback server is aborted, as on a machine without
internet; console errors and failed requests are collected so tests can assert there are none.
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest

REPO = Path(__file__).resolve().parents[2]
BROWSERS = ("chromium", "chromium-browser", "google-chrome")
ARTIFACTS = Path(os.environ.get("PHYSREG_TEST_ARTIFACTS", REPO / "results" / "screenshots"))


def browser_path() -> str:
    for b in BROWSERS:
        if path := shutil.which(b):
            return path
    if os.environ.get("CI"):
        pytest.fail("no headless Chromium (apt-get install chromium); .ci/run installs it")
    pytest.skip("no headless Chromium (apt-get install chromium)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def live_server(data: Path, extra_env: dict | None = None):
    """``physreg serve --no-demo`` on a free loopback port over ``data``; yields its base URL and env."""
    port = free_port()
    env = {**os.environ, "PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{data}/physreg.db",
           "PHYSREG_BROKER_URL": "", **(extra_env or {})}
    log = open(data / "serve.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "physreg", "serve", "--no-demo", "--port", str(port)],
                            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        t_end = time.monotonic() + 90
        while True:
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None, "physreg serve exited: " + (data / "serve.log").read_text()[-2000:]
            assert time.monotonic() < t_end, "physreg serve never answered /healthz"
            time.sleep(0.2)
        yield url, env
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        log.close()


class Page:
    """One Playwright page with offline routing and the console errors and failed requests it saw."""

    def __init__(self, page, server_url: str):
        self.page, self.errors = page, []
        host = urlparse(server_url).hostname
        page.route("**/*", lambda route: route.continue_() if urlparse(route.request.url).hostname == host
                   else route.abort())
        page.on("console", lambda m: self.errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        page.on("requestfailed", lambda r: self.errors.append(f"request failed: {r.url}"))

    def screenshot(self, name: str) -> Path:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        path = ARTIFACTS / f"{name}.png"
        self.page.screenshot(path=str(path), full_page=True)
        return path


@contextmanager
def browser():
    """A headless Chromium; yields a factory ``new_page(server_url) -> Page``."""
    from playwright.sync_api import sync_playwright

    exe = browser_path()
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu"])
        try:
            yield lambda url: Page(b.new_page(viewport={"width": 1280, "height": 900}), url)
        finally:
            b.close()
