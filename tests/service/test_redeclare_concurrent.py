"""Concurrent uploads of one file, under two declarations, to a real `physreg serve`: one submission per
declaration, and every answer names it (the duplicate check runs again under the method's lock)."""
import hashlib
import io
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from .browser import live_server
from tests.factories import truth_inverse, write_case

REPO = Path(__file__).resolve().parents[2]


def test_concurrent_same_file_uploads_make_one_submission_per_declaration(tmp_path):
    data = tmp_path / "data"
    case = write_case(data, "cc-1", "cc", t=[3.0, -2.0, 4.0])
    buf = io.BytesIO()
    np.save(buf, truth_inverse(case))
    body = buf.getvalue()
    with live_server(data) as (url, env):
        out = subprocess.run([sys.executable, "-m", "physreg", "admin", "create-team", "cc"], cwd=REPO, env=env,
                             capture_output=True, text=True, check=True).stdout
        auth = {"Authorization": "Bearer " + re.search(r"prb_\S+", out).group(0)}

        def upload(convention):
            r = httpx.post(f"{url}/api/v1/cases/cc-1/submissions", headers=auth, timeout=60,
                           files={"field": ("f.npy", body)}, data={"method": "m", "convention": convention})
            assert r.status_code in (200, 202), r.text
            return convention, r.json()["id"], r.status_code

        with ThreadPoolExecutor(8) as pool:
            answers = list(pool.map(upload, ["inverse", "forward"] * 4))
        ids = {c: {i for cc, i, _ in answers if cc == c} for c in ("inverse", "forward")}
        assert len(ids["inverse"]) == 1 and len(ids["forward"]) == 1 and ids["inverse"] != ids["forward"]
        assert sorted(code for _, _, code in answers).count(202) == 2  # one new submission per declaration
        for c, (sid,) in ids.items():
            sub = httpx.get(f"{url}/api/v1/submissions/{sid}").json()
            assert sub["convention"] == c and sub["sha256"] == hashlib.sha256(body).hexdigest()
