"""Fixtures of the participant-side tests: a live ``physreg serve`` over one small analytic public case."""
import re

import pytest

from solver.bundle import write_bundle
from tests.factories import run_physreg, smooth_affine_case
from tests.service.browser import live_server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    case = smooth_affine_case("client-1")
    case.suite = "clienttest"
    case.scene = {"suite": "clienttest", "case_id": "client-1", "split": "train", "visibility": "public",
                  "load": {"kind": "surface", "scale": 1.0}}
    bundle = write_bundle(data / "cases" / "clienttest" / "client-1.h5", case)
    with live_server(data, {"PHYSREG_EMBEDDED_MODE": "thread"}) as (url, env):
        out = run_physreg(env, "admin", "create-team", "clientlab").stdout
        token = re.search(r"prb_\S+", out).group(0)
        yield {"url": url, "env": env, "token": token, "bundle": bundle, "tmp": data}
