"""The scorer stores service.diagnostics' warnings for public cases and never runs it on hidden ones."""
import numpy as np
import pytest

from tests.factories import register, truth_inverse, write_case
from tests.factories import score_all

pytest.importorskip("service.diagnostics")


def test_sign_flip_warns_on_public_cases_only(api, data_dir):
    t = [3.0, -2.0, 4.0]
    pub = write_case(data_dir, "p1", "pub", t=t)
    hid = write_case(data_dir, "h1", "hid", visibility="hidden", t=t)
    register(api.factory, pub)
    register(api.factory, hid)
    a = api.upload("p1", -truth_inverse(pub), method="flipped").json()
    b = api.upload("h1", -truth_inverse(hid), method="flipped").json()
    score_all(api)
    pa = api.client.get(a["status_url"]).json()
    pb = api.client.get(b["status_url"]).json()
    assert pa["status"] == pb["status"] == "scored"
    assert "sign_flip_suspected" in [w["code"] for w in pa["warnings"]]
    assert pb["warnings"] == []
    # the published score is the declared reading's, warnings do not change it
    assert pa["scores"]["domain"]["eps_abs"]["mean"] > 1.0
