"""Mixed load for the reliability benchmark, and growing a database to a given number of stored
submissions (by SQL, the way years of scoring leave it, in seconds instead of hours)."""
from __future__ import annotations

import random
import threading
import time
import uuid
from collections import defaultdict

import httpx
import numpy as np

from .client import SCORED
from .faultkit import RssOverTime, upload, wait_final

MIX = (("leaderboard", 0.6), ("status", 0.3), ("upload", 0.1))


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def mixed_load(server, lab, suite: str, duration_s: float, clients: int, seed: int = 0) -> dict:
    """``clients`` closed-loop threads for ``duration_s``: leaderboard GETs, submission status GETs and
    uploads in the proportions of MIX. Then every accepted upload is waited for (lost = not scored)."""
    lat: dict[str, list[float]] = defaultdict(list)
    codes: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    accepted: list[int] = []
    lock = threading.Lock()
    with httpx.Client(timeout=30) as c:
        seed_id = upload(c, server.url, lab.token, lab.case_id, lab.field(), "load-seed").json()["id"]
    wait_final(server.url, [seed_id], timeout_s=120)
    t_end = time.monotonic() + duration_s

    def client(k: int) -> None:
        rng = random.Random(seed * 1000 + k)
        with httpx.Client(timeout=30) as c:
            while time.monotonic() < t_end:
                kind = rng.choices([m for m, _ in MIX], [w for _, w in MIX])[0]
                t = time.perf_counter()
                try:
                    if kind == "leaderboard":
                        r = c.get(f"{server.url}/api/v1/leaderboard", params={"suite": suite})
                    elif kind == "status":
                        r = c.get(f"{server.url}/api/v1/submissions/{rng.choice(accepted or [seed_id])}")
                    else:
                        r = upload(c, server.url, lab.token, lab.case_id, lab.field(), f"load-{k}")
                    code = str(r.status_code)
                except httpx.HTTPError as exc:
                    r, code = None, type(exc).__name__
                dt = time.perf_counter() - t
                with lock:
                    lat[kind].append(dt)
                    codes[kind][code] += 1
                    if kind == "upload" and r is not None and r.status_code == 202:
                        accepted.append(r.json()["id"])

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    with RssOverTime(server.pid, 1.0) as rss:
        t0 = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.monotonic() - t0
        t1 = time.monotonic()
        final = wait_final(server.url, accepted, timeout_s=600)
        drain = time.monotonic() - t1
    kinds = {}
    for kind, xs in lat.items():
        errors = sum(n for code, n in codes[kind].items() if not code.isdigit() or code.startswith("5"))
        kinds[kind] = {"requests": len(xs), "per_s": round(len(xs) / wall, 1), "p50_ms": round(1e3 * _pct(xs, 50), 1),
                       "p99_ms": round(1e3 * _pct(xs, 99), 1), "errors": errors,
                       "codes": dict(sorted(codes[kind].items()))}
    total = sum(len(xs) for xs in lat.values())
    lost = [i for i in accepted if final.get(i, {}).get("status") not in SCORED]
    return {"clients": clients, "duration_s": round(wall, 1), "requests": total, "per_s": round(total / wall, 1),
            "errors": sum(k["errors"] for k in kinds.values()), "kinds": kinds, "uploads_accepted": len(accepted),
            "lost": len(lost), "drain_s": round(drain, 1), "rss_mb": rss.samples}


def grow(db_url: str, n_submissions: int, n_methods: int = 100) -> dict:
    """Copy one scored submission (and its score rows) ``n_submissions`` times over ``n_methods`` new
    methods of its team, directly in the database (the server must be stopped). Returns the counts."""
    from sqlalchemy import MetaData, create_engine, func, insert, select

    engine = create_engine(db_url)
    try:
        meta = MetaData()
        meta.reflect(engine, only=["methods", "submissions", "scores"])
        methods, subs, scores = meta.tables["methods"], meta.tables["submissions"], meta.tables["scores"]
        with engine.begin() as conn:
            tmpl = conn.execute(select(subs).where(subs.c.status == "scored").order_by(subs.c.id)).mappings().first()
            rows = [dict(r) for r in conn.execute(select(scores).where(scores.c.submission_id == tmpl["id"]))
                    .mappings()]
            mrow = dict(conn.execute(select(methods).where(methods.c.id == tmpl["method_id"])).mappings().one())
            mids = []
            for k in range(n_methods):
                m = {**mrow, "name": f"grown-{k}-{uuid.uuid4().hex[:6]}"}
                m.pop("id")
                mids.append(conn.execute(insert(methods).values(**m)).inserted_primary_key[0])
            for k in range(n_submissions):
                s = {**tmpl, "method_id": mids[k % n_methods], "sha256": uuid.uuid4().hex * 2}
                s.pop("id")
                sid = conn.execute(insert(subs).values(**s)).inserted_primary_key[0]
                conn.execute(insert(scores), [{**{c: v for c, v in r.items() if c != "id"}, "submission_id": sid}
                                              for r in rows])
            n_sub = conn.scalar(select(func.count()).select_from(subs))
            n_scores = conn.scalar(select(func.count()).select_from(scores))
    finally:
        engine.dispose()
    return {"submissions": n_sub, "score_rows": n_scores, "methods_added": n_methods}
