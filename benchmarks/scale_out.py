"""Scale-out on the real Redis and PostgreSQL, loopback only (issue 12, "Benchmarks").

    python -m benchmarks.scale_out [--submissions 120] [--suite pelvis-quick] [--cases K] [--only scoring|build]
                                   [--size XxYxZ] [--worker-threads 1]

(a) exactly once: ``physreg serve`` (PostgreSQL, Redis) and 2 ``physreg worker`` processes score N
    submissions uploaded by 16 concurrent clients; per submission the DB holds one row per
    (region, metric), the same count for all, ``attempts`` = 1, and the worker logs name it scored once.
(b) throughput: N uploads queued first, then 1 worker started (then, afresh, 2); submissions per
    second from the first ``started_at`` to the last ``finished_at`` the API reports; the ratio. Also
    the warm rate (``steady``), which leaves out each worker's first scoring (bundle load, masks).
    Both runs are checked as (a) too. Deliveries are counted: a worker's start republishes the queued
    rows only when the broker holds fewer messages than there are queued rows (service.worker), and the
    claim refuses any duplicate ("not claimable" in the log, counted).
(c) ``build-suite --distributed`` of ``--suite`` (its first ``--cases`` cases) with 1 build worker,
    then 2 (``physreg build-worker``), the same hidden secret both times; wall time and ratio.
    ``--suite tiny`` is a 1-anatomy 4 mm suite for smoke runs; the build times are in the results file.

Workers run with ``--worker-threads`` threads each (default 1): with N workers on an N-core host, each
stands for one machine of a cluster; the compiled scoring kernels otherwise use every core in one worker.

Each scoring phase uses a fresh PostgreSQL database (dropped afterwards) and its own queue and
Redis key prefix (deleted afterwards). Every figure carries the load average (``os.getloadavg``)
at its start and end: ratios measured on a shared machine say little.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import tempfile
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path

import httpx
import numpy as np

from benchmarks.faultkit import Proc, Server, cli, npy_bytes, upload, wait_final
from benchmarks.service_perf import make_case

log = logging.getLogger("scale_out")
PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/test"
REDIS_URL = "redis://127.0.0.1:6379/0"
SUITE = "scaleout-hidden"
CASE = "scaleout-case"


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _wait_ready(proc: Proc, timeout_s: float = 120.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if b" ready." in proc.log_path.read_bytes():
            return
        if proc.proc.poll() is not None:
            raise RuntimeError(f"{proc.args[0]} exited ({proc.proc.returncode}):\n{proc.log_text()}")
        time.sleep(0.1)
    raise RuntimeError(f"{proc.args[0]} not ready in {timeout_s:.0f} s:\n{proc.log_text()}")


class PgDatabase:
    """A fresh PostgreSQL database for one phase, dropped on exit."""

    def __init__(self, admin_url: str):
        self.admin, self.name = admin_url, f"scaleout_{uuid.uuid4().hex[:10]}"
        base = admin_url.rsplit("/", 1)[0].split("://", 1)[1]
        self.url = f"postgresql+psycopg://{base}/{self.name}"

    def _exec(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(self.admin, autocommit=True, connect_timeout=5) as c:
            c.execute(sql)

    def __enter__(self) -> "PgDatabase":
        self._exec(f'CREATE DATABASE "{self.name}"')
        return self

    def __exit__(self, *exc) -> None:
        self._exec(f'DROP DATABASE IF EXISTS "{self.name}" WITH (FORCE)')

    def rows(self, sql: str) -> list[tuple]:
        """Run one SQL query and return its rows."""
        import psycopg

        with psycopg.connect(self.url.replace("+psycopg", ""), connect_timeout=5) as c:
            return list(c.execute(sql).fetchall())


def _drop_keys(redis_url: str, tag: str) -> None:
    import redis

    r = redis.Redis.from_url(redis_url)
    for key in r.scan_iter(match=f"*{tag}*"):
        r.delete(key)


def _celery_env(redis_url: str, tag: str) -> dict:
    return {"PHYSREG_BROKER_URL": redis_url, "PHYSREG_CELERY_QUEUE": tag, "PHYSREG_CELERY_KEY_PREFIX": tag + ":",
            "PHYSREG_BUILD_QUEUE": tag + "-build"}


def _thread_env(n: int) -> dict:
    """Thread caps of a worker process (numba kernels, BLAS, OpenMP); 0 leaves the libraries' defaults."""
    if n <= 0:
        return {}
    return {k: str(n) for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


def exactly_once(db: PgDatabase, ids: list[int], worker_logs: list[str]) -> dict:
    """Score rows, attempts and worker-log lines per submission: each must show one scoring."""
    rows = db.rows("SELECT s.id, s.status, s.attempts, COUNT(sc.id) FROM submissions s "
                   "LEFT JOIN scores sc ON sc.submission_id = s.id GROUP BY s.id, s.status, s.attempts")
    by_id = {r[0]: r for r in rows}
    text = "\n".join(worker_logs)
    scored_lines = {i: len(re.findall(rf"scored submission {i} \(", text)) for i in ids}
    received = len(re.findall(r"Task physreg\.score_submission\[[^\]]+\] received", text))
    counts = sorted({by_id[i][3] for i in ids if i in by_id})
    ok = (len(by_id) == len(ids) and all(by_id[i][1] == "scored" and by_id[i][2] == 1 for i in ids if i in by_id)
          and len(counts) == 1 and counts[0] > 0 and all(n == 1 for n in scored_lines.values()))
    return {"submissions": len(ids), "rows_in_db": len(by_id), "score_rows_per_submission": counts,
            "not_scored": [i for i in ids if by_id.get(i, (0, ""))[1] != "scored"],
            "attempts_not_1": [i for i in ids if i in by_id and by_id[i][2] != 1],
            "log_scored_lines_not_1": {i: n for i, n in scored_lines.items() if n != 1},
            "task_deliveries_in_logs": received, "duplicate_deliveries_refused_in_logs": len(re.findall(
                r"not claimable \(already done", text)), "exactly_once": ok}


def scoring_phase(n_workers: int, n_subs: int, size, args, tmp: Path, backlog: bool) -> dict:
    """``n_workers`` Celery workers and the API on a fresh database score ``n_subs`` concurrent uploads;
    ``backlog``: the workers start once every upload is queued (throughput of scoring alone)."""
    from solver.bundle import write_bundle

    tag = f"scaleout-{uuid.uuid4().hex[:8]}"
    root = tmp / f"score-{n_workers}w-{'backlog' if backlog else 'live'}"
    data = root / "data"
    bundle = make_case(size, CASE, SUITE, "hidden")
    write_bundle(data / "cases" / SUITE / f"{CASE}.h5", bundle)
    load0 = _load()
    with PgDatabase(args.pg_admin_url) as db:
        env = {"PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": db.url, "PHYSREG_SUBMISSIONS_PER_DAY": "0",
               "PHYSREG_TEAM_SUBMISSIONS_PER_DAY": "0", "PHYSREG_ACCESS_LOG": "0", "PHYSREG_MAX_QUEUED": "0",
               "PHYSREG_REPUBLISH_AFTER_S": str(args.republish_after_s),
               **_celery_env(args.redis_url, tag)}
        token = cli(env, "admin", "create-team", "scaleout").splitlines()[-1]
        workers = [Proc(["worker"], {**env, **_thread_env(args.worker_threads)}, root / f"worker-{k}.log")
                   for k in range(n_workers)]
        server = Server(env, root / "server.log")
        try:
            if not backlog:
                _start_all(workers)
            server.start()
            fields = [npy_bytes(bundle.inverse + np.float32(1e-5 * (k + 1))) for k in range(n_subs)]

            def send(k: int) -> int:
                with httpx.Client(timeout=120) as c:
                    r = upload(c, server.url, token, CASE, fields[k], f"m{k:04d}")
                if r.status_code != 202:
                    raise RuntimeError(f"upload {k}: {r.status_code} {r.text[:200]}")
                return r.json()["id"]

            t0 = time.perf_counter()
            with ThreadPoolExecutor(args.clients) as pool:
                ids = list(pool.map(send, range(n_subs)))
            upload_s = time.perf_counter() - t0
            if backlog:
                _start_all(workers)
            final = wait_final(server.url, ids, timeout_s=args.timeout_s, interval_s=1.0)
        finally:
            server.stop()
            for w in workers:
                w.stop()
            _drop_keys(args.redis_url, tag)
        check = exactly_once(db, ids, [w.log_path.read_text(errors="replace") for w in workers])
    scored = [f for f in final.values() if f.get("status") == "scored"]
    start = min(datetime.fromisoformat(f["started_at"]) for f in scored) if scored else None
    end = max(datetime.fromisoformat(f["finished_at"]) for f in scored) if scored else None
    span = (end - start).total_seconds() if scored else None
    return {"workers": n_workers, "backlog": backlog, "submissions": n_subs, "voxels": int(np.prod(size)),
            "upload_wall_s": upload_s, "scoring_span_s": span,
            "scores_per_s": len(scored) / span if scored and span else None,
            "steady": steady_rate([datetime.fromisoformat(f["finished_at"]) for f in scored], n_workers),
            "check": check, "loadavg_start": load0, "loadavg_end": _load()}


def steady_rate(finished: list, n_workers: int) -> dict:
    """Warm throughput: scores per second after each worker's first scoring, which loads the bundle and
    builds the region masks (about 2 s at 2.46 M voxels). Every worker starts on the queued backlog at
    once, so the first ``n_workers`` completions are those first scorings; the rate counts the later
    ones, from the ``n_workers``-th completion to the last."""
    done = sorted(finished)
    if len(done) <= n_workers:
        return {"scores_per_s": None, "counted": 0, "span_s": None}
    span = (done[-1] - done[n_workers - 1]).total_seconds()
    n = len(done) - n_workers
    return {"scores_per_s": n / span if span > 0 else None, "counted": n, "span_s": span}


def _start_all(procs: list[Proc]) -> None:
    for w in procs:
        w.start()
    for w in procs:
        _wait_ready(w)


def build_phase(n_workers: int, args, tmp: Path, secret: str) -> dict:
    """``build-suite --distributed`` of the chosen cases with ``n_workers`` build workers; wall time."""
    from solver import suites
    from solver.build_coordinator import build_suite_distributed

    tag = f"scaleout-build-{uuid.uuid4().hex[:8]}"
    root = tmp / f"build-{n_workers}w"
    env = {"PHYSREG_DATA_DIR": str(root / "data"), "PHYSREG_SUITE_SECRET": secret,
           **_celery_env(args.redis_url, tag)}
    names = [sc.case_id for sc in suites.split_scenes(args.suite, "train")
             + suites.split_scenes(args.suite, "test", secret)][: args.cases]
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the coordinator (this process) publishes with the workers' settings
    workers = [Proc(["build-worker"], {**env, **_thread_env(args.worker_threads)}, root / f"build-worker-{k}.log")
               for k in range(n_workers)]
    root.mkdir(parents=True, exist_ok=True)
    load0 = _load()
    try:
        _start_all(workers)
        t0 = time.perf_counter()
        res = build_suite_distributed(args.suite, root / "data" / "cases", force=True, progress=False, only=names)
        wall = time.perf_counter() - t0
    finally:
        for w in workers:
            w.stop()
        _drop_keys(args.redis_url, tag)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return {"workers": n_workers, "cases": names, "wall_s": wall, "built": len(res["built"]),
            "failed": res["failed"], "beyond_model": [b["case_id"] for b in res["beyond_model"]],
            "case_s": {b["case_id"]: round(b["time_s"], 1) for b in res["built"]},
            "by_worker": sorted({b["worker"] for b in res["built"]}), "loadavg_start": load0, "loadavg_end": _load()}


def _tiny_suite() -> None:
    from solver import suites
    from solver.scene import GridSpec, MeshSettings

    suites.SUITES.setdefault("tiny", suites.SuiteSpec(
        grid=GridSpec(size=(40, 30, 36), spacing=(4.0, 4.0, 4.0)),
        mesh=MeshSettings(coarse_voxels=4, levels=[1.0], select_level=False), n_train=1, n_test=1, ladder=()))


def main(argv: list[str] | None = None) -> dict:
    """Run the scale-out benchmark and write its results file; returns the results."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--submissions", type=int, default=120, help="uploads per scoring phase (a: at least 100)")
    p.add_argument("--size", default="48x36x44", help="grid of the scored case, XxYxZ (pelvis-quick's)")
    p.add_argument("--clients", type=int, default=16, help="concurrent upload clients")
    p.add_argument("--suite", default="pelvis-quick", help="suite of (c); 'tiny' = 1 anatomy, 4 cases")
    p.add_argument("--cases", type=int, default=None, help="(c) builds the suite's first K cases (default all)")
    p.add_argument("--only", choices=["scoring", "build"], default=None)
    p.add_argument("--redis-url", default=os.environ.get("PHYSREG_BENCH_REDIS_URL", REDIS_URL))
    p.add_argument("--pg-admin-url", default=os.environ.get("PHYSREG_BENCH_PG_ADMIN_URL", PG_ADMIN))
    p.add_argument("--republish-after-s", type=float, default=600.0,
                   help="workers' periodic sweep republishes rows queued longer than this (service default 300 s); "
                        "any duplicate delivery is counted in each phase's check")
    p.add_argument("--worker-threads", type=int, default=1,
                   help="threads of each worker process (numba, BLAS): 1 makes each worker one core, as one "
                        "machine of N would be; on this 2-core host a worker left at the default already uses "
                        "both cores, so 2 of them cannot be faster than 1 (0: the libraries' defaults)")
    p.add_argument("--timeout-s", type=float, default=1800.0, help="bound on each scoring phase's wait")
    p.add_argument("--out", default="results/scale_out.json")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if args.suite == "tiny":
        _tiny_suite()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    res: dict = {"cpu_count": os.cpu_count(), "loadavg_at_start": _load(), "args": vars(args),
                 "note": "ratios need a quiet machine: every phase carries its load average"}
    with tempfile.TemporaryDirectory(prefix="physreg-scaleout-") as tmp:
        tmp = Path(tmp)
        if args.only in (None, "scoring"):
            live = scoring_phase(2, args.submissions, size, args, tmp, backlog=False)
            one = scoring_phase(1, args.submissions, size, args, tmp, backlog=True)
            two = scoring_phase(2, args.submissions, size, args, tmp, backlog=True)
            res["a_exactly_once_2_workers"] = live
            res["b_scoring"] = {"one_worker": one, "two_workers": two,
                                "ratio_2_over_1": (two["scores_per_s"] / one["scores_per_s"]
                                                   if one["scores_per_s"] and two["scores_per_s"] else None),
                                "steady_ratio_2_over_1": (two["steady"]["scores_per_s"] / one["steady"]["scores_per_s"]
                                                          if one["steady"]["scores_per_s"]
                                                          and two["steady"]["scores_per_s"] else None)}
            log.info("scoring: %.2f/s with 1 worker, %.2f/s with 2; exactly once: %s (live), %s, %s",
                     one["scores_per_s"] or 0, two["scores_per_s"] or 0, live["check"]["exactly_once"],
                     one["check"]["exactly_once"], two["check"]["exactly_once"])
        if args.only in (None, "build"):
            secret = uuid.uuid4().hex + uuid.uuid4().hex  # the same hidden cases in both runs
            b1 = build_phase(1, args, tmp, secret)
            b2 = build_phase(2, args, tmp, secret)
            res["c_build"] = {"suite": args.suite, "one_worker": b1, "two_workers": b2,
                              "speedup_2_over_1": b1["wall_s"] / b2["wall_s"]}
            log.info("build of %d case(s): %.1f s with 1 worker, %.1f s with 2", len(b1["cases"]), b1["wall_s"],
                     b2["wall_s"])
    res["loadavg_at_end"] = _load()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1, sort_keys=True, default=str))
    log.info("wrote %s", args.out)
    return res


if __name__ == "__main__":
    main()
