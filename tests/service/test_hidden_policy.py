"""The hidden-suite policy against the differential probe of issue 9, run through the HTTP API.

The probe: zeros on every hidden case, then +-1e5 mm along x on one case at a time. With "latest
submission per case wins" and full-precision aggregates A over n cases,
    A(+c on k) + A(-c on k) - 2 A(zeros) = (2e5 - 2 z_k) / n   (|u + c| ~ 1e5 + u_x to first order)
gives the zero field's hidden per-case score z_k = mean |u| of case k. The policy
(README "Hidden-suite policy") must make every such recovery fail.
"""
import numpy as np
import pytest

from tests.factories import register, truth_inverse, write_case
from tests.factories import score_all

N = 5
C = 1e5


@pytest.fixture
def hidden5(api, data_dir):
    rng = np.random.default_rng(7)
    paths = {}
    for k in range(N):
        A = np.diag(rng.uniform(-0.04, 0.04, 3))
        t = rng.uniform(-2.0, 2.0, 3)
        paths[f"hx{k}"] = write_case(data_dir, f"hx{k}", "hidx", visibility="hidden", A=A, t=t)
        register(api.factory, paths[f"hx{k}"])
    return paths


def _true_zero_scores(paths) -> dict[str, float]:
    from solver.bundle import read_bundle
    from solver.fields import norm

    out = {}
    for cid, p in paths.items():
        b = read_bundle(p)
        out[cid] = float(norm(b.forward.astype(np.float64))[b.valid].mean())
    return out


def _field(path, c: float, dtype=np.float32) -> np.ndarray:
    f = np.zeros_like(truth_inverse(path), dtype=dtype)
    f[..., 0] = c
    return f


def _aggregate(api, method: str) -> float | None:
    board = api.client.get("/api/v1/leaderboard", params={"suite": "hidx", "region": "domain"}).json()
    rows = [r for r in board["rows"] if r["method"] == method]
    return rows[0]["mean"] if rows else None


def _recover(a0, ap, am) -> float | None:
    if None in (a0, ap, am):
        return None
    return C - N / 2 * (ap + am - 2 * a0)


def test_differential_probe_recovers_nothing(api, hidden5):
    true = _true_zero_scores(hidden5)
    ids = list(hidden5)
    # 1. the probe as the issue ran it: one method, resubmissions overwrite one case at a time
    for cid in ids:
        assert api.upload(cid, _field(hidden5[cid], 0.0), method="probe").status_code == 202
    score_all(api)
    a0 = _aggregate(api, "probe")
    recovered = {}
    for cid in ids:
        agg = {}
        for sign in (1, -1):
            r = api.upload(cid, _field(hidden5[cid], sign * C), method="probe")
            if r.status_code == 202:
                score_all(api)
            else:  # refused: one scored submission per method and case
                assert r.status_code == 409 and r.json()["error"]["code"] == "hidden_resubmission", r.text
            agg[sign] = _aggregate(api, "probe")
        api.upload(cid, _field(hidden5[cid], 0.0, np.float64), method="probe")  # restore zeros (new bytes)
        score_all(api)
        recovered[cid] = _recover(a0, agg[1], agg[-1])
    _assert_not_recovered(recovered, true)

    # 2. the adapted probe: a new method (version) for every probe, zeros elsewhere
    recovered = {}
    for cid in ids:
        agg = {}
        for sign in (1, -1):
            name = f"p-{cid}-{'plus' if sign > 0 else 'minus'}"
            for other in ids:
                f = _field(hidden5[other], sign * C if other == cid else 0.0)
                assert api.upload(other, f, method=name).status_code == 202
            score_all(api)
            agg[sign] = _aggregate(api, name)
        recovered[cid] = _recover(a0, agg[1], agg[-1])
    _assert_not_recovered(recovered, true)

    # what the board does show: the first complete method, rounded to the ladder step
    board = api.client.get("/api/v1/leaderboard", params={"suite": "hidx", "format": "csv"}).text
    for v in true.values():
        assert f"{v:.4f}" not in board


def _assert_not_recovered(recovered: dict, true: dict) -> None:
    for cid, v in recovered.items():
        assert v is None or abs(v - true[cid]) > 0.05, (cid, v, true[cid])


def _rows(*specs):
    return [dict(team=t, mean=v, done_at=i, method_id=i, std=0.1, display="") for i, (t, v) in enumerate(specs)]


def test_ladder_releases_only_improvements_beyond_the_step_rounded():
    from service.ladder import release, round_to

    rows = _rows(("a", 1.2345), ("a", 1.2300), ("a", 1.2100), ("a", 5.0), ("b", 3.0), ("a", None), ("a", 1.1951))
    release(rows, "lower", 0.01)
    # 1.2300 is not below 1.23 - 0.01; 1.21 is; 1.1951 is below 1.21 - 0.01 (team b has its own ladder)
    assert [r["mean"] for r in rows] == [1.23, None, 1.21, None, 3.0, None, 1.2]
    assert all(r["std"] is None for r in rows)
    assert "not better" in rows[1]["display"] and rows[2]["display"] == "1.21"
    higher = _rows(("a", 0.9001), ("a", 0.9005), ("a", 0.9021))
    release(higher, "higher", 0.001)
    assert [r["mean"] for r in higher] == [0.9, None, 0.902]
    for v in np.random.default_rng(1).uniform(-50, 50, 200):
        assert abs(round_to(v, 0.01) - v) <= 0.005 + 1e-12 and round_to(round_to(v, 0.01), 0.01) == round_to(v, 0.01)
