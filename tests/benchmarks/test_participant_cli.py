"""`physreg validate` and what `physreg submit` prints, against a real `physreg serve` subprocess."""
import json

import httpx
import numpy as np

from solver.bundle import BundleReader
from tests.factories import run_physreg


def _field(server, tmp_path, sign=1.0, name="f.npy"):
    with BundleReader(server["bundle"]) as b:
        inverse = b.array("truth/inverse")
    path = tmp_path / name
    np.save(path, sign * inverse)
    return path


def test_validate_a_correct_field_says_so_and_stores_nothing(server, tmp_path):
    before = httpx.get(server["url"] + "/api/v1/leaderboard", params={"suite": "clienttest"}).json()["rows"]
    r = run_physreg(server["env"], "validate", str(_field(server, tmp_path)), "--case", "client-1", "--url", server["url"],
             "--token", server["token"], check=False)
    assert r.returncode == 0, r.stderr + r.stdout
    assert "no warning" in r.stdout and "it would score" in r.stdout and "nothing stored" in r.stdout
    assert "prostate" in r.stdout and "eps_abs mean 0.000 mm" in r.stdout
    after = httpx.get(server["url"] + "/api/v1/leaderboard", params={"suite": "clienttest"}).json()["rows"]
    assert after == before  # a dry run puts nothing on the board


def test_validate_names_a_wrong_declaration_and_exits_1(server, tmp_path):
    args = ["validate", str(_field(server, tmp_path)), "--case", "client-1", "--convention", "forward",
            "--url", server["url"], "--token", server["token"]]
    r = run_physreg(server["env"], *args, check=False)
    assert r.returncode == 1
    assert "warning: worse than doing nothing" in r.stdout and "swap fixed and moving" in r.stdout
    body = json.loads(run_physreg(server["env"], *args, "--json", check=False).stdout)
    assert body["ok"] is False and body["stored"] is False and body["declared"]["convention"] == "forward"
    assert "convention_suspected" in [w["code"] for w in body["warnings"]]


def test_validate_uses_physreg_url_and_reports_server_errors(server, tmp_path):
    env = {**server["env"], "PHYSREG_URL": server["url"], "PHYSREG_TOKEN": server["token"]}
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((3, 4, 5, 3), np.float32))
    r = run_physreg(env, "validate", str(bad), "--case", "client-1", check=False)  # no --url: $PHYSREG_URL
    assert r.returncode == 1 and "wrong_grid" in r.stderr
    r = run_physreg(env, "validate", str(bad), "--case", "nope", check=False)
    assert r.returncode == 1 and "404" in r.stderr


def test_submit_prints_warnings_in_plain_words_and_the_page_link(server, tmp_path):
    env = {**server["env"], "PHYSREG_URL": server["url"]}
    r = run_physreg(env, "submit", "--token", server["token"], "--case", "client-1", "--method", "flipped",
             "--field", str(_field(server, tmp_path, -1.0)), "--wait", check=False)
    assert r.returncode == 0, r.stderr
    assert "warning: worse than doing nothing" in r.stdout and "the field scores" in r.stdout
    page = [line for line in r.stdout.splitlines() if line.startswith("page: ")]
    assert page and page[0].startswith(f"page: {server['url']}/submissions/")
    assert "httpx" not in r.stderr and "HTTP Request" not in r.stderr  # no log line per poll
    assert "upload" not in r.stderr  # no progress bar when stdout is not a terminal ...
    r = run_physreg(env, "submit", "--token", server["token"], "--case", "client-1", "--method", "flipped2",
             "--field", str(_field(server, tmp_path, -1.0, "g.npy")), "--progress", check=False)
    assert r.returncode == 0 and "upload client-1" in r.stderr  # ... unless --progress asks for one
    assert "scores and warnings appear on its page" in r.stdout
