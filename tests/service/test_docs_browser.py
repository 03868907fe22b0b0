"""/docs in a real headless Chromium with every host but the loopback server blocked: the API docs render offline.

Swagger UI builds the operation list in JavaScript, so operation blocks appear only if its bundle
loaded from the server itself and ran.
"""
from __future__ import annotations

import httpx
import pytest

from .browser import browser, live_server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(tmp_path_factory.mktemp("docsdata")) as (url, _env):
        yield url


def test_swagger_ui_renders_offline_without_console_errors(server):
    raw = httpx.get(server + "/docs").text
    assert "cdn" not in raw.lower() and "/api/v1/leaderboard" not in raw  # the operations come from JS
    with browser() as new_page:
        p = new_page(server)
        p.page.goto(server + "/docs")
        p.page.wait_for_selector(".opblock", timeout=30_000)
        paths = p.page.locator(".opblock-summary-path").all_inner_texts()
        p.screenshot("docs")
        assert any("/api/v1/leaderboard" in x for x in paths)
        assert any("/api/v1/cases/{case_id}/submissions" in x.replace("\u200b", "") for x in paths)
        assert p.errors == []


def test_blocked_assets_are_seen_by_the_same_check(server, tmp_path):
    """Negative control: a page that loads Swagger UI from a CDN renders nothing and reports the failure."""
    with browser() as new_page:
        p = new_page(server)
        p.page.route(server + "/cdn-page", lambda route: route.fulfill(
            content_type="text/html",
            body='<div id="swagger-ui"></div><script src="https://cdn.example.org/swagger-ui-bundle.js"></script>'))
        p.page.goto(server + "/cdn-page")
        p.page.wait_for_timeout(500)
        assert p.page.locator(".opblock").count() == 0
        assert any("cdn.example.org" in e for e in p.errors)
