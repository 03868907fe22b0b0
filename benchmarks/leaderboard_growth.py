"""Leaderboard latency under mixed load at a fresh and at a grown database, side by side.

    python -m benchmarks.leaderboard_growth [--out results/leaderboard_growth.json] [--submissions 2500]
                                            [--duration 15] [--readers 4]

The real server (``physreg serve``, embedded worker, SQLite in a temp DATA_DIR) on small analytic
public cases, spoken to over HTTP only, like any participant. Two phases on the same server set-up:

1. fresh: a few methods uploaded and scored over HTTP;
2. grown: the server is stopped, ``--submissions`` scored submissions (rounds of resubmissions by
   many methods) are inserted directly with sqlite3 for speed, each with the score rows a real
   scoring wrote (copied from a phase-1 submission), and ``latest_scores`` is rebuilt as the
   server's score writes would have left it; the server restarts.

In each phase, for ``--duration`` s, ``--readers`` closed-loop threads GET four leaderboard views
(JSON and CSV, two regions) while one writer uploads a new field every ~0.2 s, which the embedded
worker scores, so the score generation keeps changing (issue 9: every score used to clear the
cache, and one render cost O(all score rows)). Reported per phase: leaderboard requests/s,
p50/p99/max ms, errors, uploads scored, score rows stored. Beside it, on the grown database, the
board's query as it was (every score row of the view, latest per case chosen in Python) against the
query on ``latest_scores``, timed in this process with sqlite3.

One module (about 300 lines) because it is one command whose two phases share the server set-up,
the mixed load and the grown database.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sqlite3
import tempfile
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .live import Server, cli, wait_scored
from .service_perf import upload
from .synthetic import make_case

log = logging.getLogger(__name__)

SUITE = "growth"
N_CASES = 5
SIZE = (24, 24, 16)
VIEWS = [{"region": "domain"}, {"region": "prostate"}, {"region": "domain", "format": "csv"},
         {"region": "bladder", "metric": "eps_abs_p95"}]
STATS = ("mean", "std", "median", "p95", "max")


def mixed_load(url: str, token: str, files: list[tuple[str, Path]], duration_s: float, readers: int) -> dict:
    """Readers GET the board in a closed loop while one writer uploads (and the server scores)."""
    import httpx

    stop = threading.Event()
    lat: list[float] = []
    errors = [0]
    uploaded: list[int] = []
    lock = threading.Lock()

    def reader(i: int) -> None:
        with httpx.Client(timeout=30) as c:
            k = i
            while not stop.is_set():
                params = {"suite": SUITE, **VIEWS[k % len(VIEWS)]}
                k += 1
                t0 = time.perf_counter()
                r = c.get(f"{url}/api/v1/leaderboard", params=params)
                dt = time.perf_counter() - t0
                with lock:
                    lat.append(dt)
                    errors[0] += r.status_code != 200

    upload_errors: list[str] = []

    def writer() -> None:
        with httpx.Client(timeout=60) as c:
            for n, (cid, path) in enumerate(files):
                if stop.is_set():
                    return
                try:
                    uploaded.append(upload(c, url, token, cid, path, path.stem)[1]["id"])
                except (RuntimeError, httpx.HTTPError) as exc:
                    upload_errors.append(str(exc)[:200])
                stop.wait(0.2)

    threads = [threading.Thread(target=reader, args=(i,)) for i in range(readers)] + [threading.Thread(target=writer)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    time.sleep(duration_s)
    stop.set()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    with httpx.Client(timeout=60) as c:
        done = wait_scored(c, url, uploaded, timeout_s=300)
    a = np.asarray(lat) * 1000.0
    return {"readers": readers, "duration_s": wall, "requests": int(a.size), "requests_per_s": a.size / wall,
            "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()),
            "errors": errors[0], "uploads": len(uploaded), "upload_errors": upload_errors,
            "uploads_scored": sum(d["status"] == "scored" for d in done.values()), "latencies_s": lat}


def _rows(db: Path, sql: str, *args) -> list[tuple]:
    with sqlite3.connect(db) as con:
        return con.execute(sql, args).fetchall()


def grow(db: Path, n_submissions: int, n_methods: int = 0) -> dict:
    """Insert ``n_submissions`` scored submissions with real score rows: rounds of resubmissions over
    the existing methods x cases (history grows, the board does not), plus ``n_methods`` new methods."""
    now = datetime.now(timezone.utc).replace(tzinfo=None).isoformat(sep=" ")
    with sqlite3.connect(db) as con:
        template_sid = con.execute("SELECT MIN(id) FROM submissions WHERE status = 'scored'").fetchone()[0]
        template = con.execute(f"SELECT region, metric, {', '.join(STATS)} FROM scores WHERE submission_id = ?",
                               (template_sid,)).fetchall()
        team = con.execute("SELECT team_id FROM methods LIMIT 1").fetchone()[0]
        cases = [r[0] for r in con.execute("SELECT id FROM cases ORDER BY id")]
        mids = [r[0] for r in con.execute("SELECT id FROM methods ORDER BY id")]
        for m in range(n_methods):
            cur = con.execute("INSERT INTO methods (team_id, name, description, url, version, parameters, created_at) "
                              "VALUES (?, ?, '', '', '', '{}', ?)", (team, f"grown-{m}", now))
            mids.append(cur.lastrowid)
        rng = np.random.default_rng(0)
        for n in range(n_submissions):
            mid, cpk = mids[n % len(mids)], cases[(n // len(mids)) % len(cases)]
            cur = con.execute(
                "INSERT INTO submissions (method_id, case_id, file_path, filename, size_bytes, sha256, format, "
                "convention, frame, units, runtime_s, status, warnings, attempts, created_at, started_at, finished_at) "
                "VALUES (?, ?, 'uploads/none.npy', 'f.npy', 0, ?, 'npy', 'inverse', 'lps', 'mm', 1.0, 'scored', '[]', "
                "1, ?, ?, ?)", (mid, cpk, f"{n:064x}", now, now, now))
            scale = float(rng.uniform(0.5, 2.0))
            con.executemany(f"INSERT INTO scores (submission_id, region, metric, {', '.join(STATS)}) "
                            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                            [(cur.lastrowid, r, m, *[None if v is None else v * scale for v in vals])
                             for r, m, *vals in template])
        # latest_scores as write_scores leaves it: the latest scored submission per method and case
        con.execute("DELETE FROM latest_scores")
        con.execute(f"""INSERT INTO latest_scores (method_id, case_id, region, metric, submission_id, {', '.join(STATS)})
            SELECT s.method_id, s.case_id, sc.region, sc.metric, s.id, {', '.join('sc.' + k for k in STATS)}
            FROM submissions s JOIN scores sc ON sc.submission_id = s.id
            WHERE s.status = 'scored' AND s.id = (SELECT MAX(s2.id) FROM submissions s2
                WHERE s2.method_id = s.method_id AND s2.case_id = s.case_id AND s2.status = 'scored')""")
    return counts(db)


def counts(db: Path) -> dict:
    """Row counts of submissions, scores and latest_scores."""
    return {t: _rows(db, f"SELECT COUNT(*) FROM {t}")[0][0] for t in ("submissions", "scores", "latest_scores")}


def query_ms(db: Path, repeats: int = 20) -> dict:
    """The board's query on all score rows (as before latest_scores) against the one on latest_scores."""
    old = ("SELECT s.method_id, s.case_id, s.id, s.runtime_s, sc.mean FROM submissions s "
           "JOIN scores sc ON sc.submission_id = s.id WHERE s.status = 'scored' AND sc.region = 'domain' "
           "AND sc.metric = 'eps_abs' ORDER BY s.id")
    new = ("SELECT l.method_id, l.case_id, l.mean, s.runtime_s, s.finished_at FROM latest_scores l "
           "JOIN submissions s ON s.id = l.submission_id WHERE l.region = 'domain' AND l.metric = 'eps_abs'")
    out = {}
    with sqlite3.connect(db) as con:
        for name, sql in (("all_score_rows", old), ("latest_scores", new)):
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                rows = con.execute(sql).fetchall()
                if name == "all_score_rows":
                    latest = {}
                    for mid, cpk, _sid, runtime, v in rows:
                        latest[(mid, cpk)] = (v, runtime)
                ts.append(time.perf_counter() - t0)
            out[name] = {"median_ms": float(np.median(ts) * 1000), "rows_read": len(rows)}
    return out


def _seed(env: dict, tmp: Path, token: str, bundles: dict) -> None:
    """Three methods uploaded over HTTP to every case and scored (the fresh database)."""
    import httpx

    with Server(env, tmp / "server-seed.log") as srv, httpx.Client(timeout=60) as c:
        ids = []
        for m in range(3):
            for cid, b in bundles.items():
                fp = tmp / f"seed-{m}-{cid}.npy"
                np.save(fp, (b.inverse + np.float32(0.05 * m)).astype(np.float32))
                ids.append(upload(c, srv.url, token, cid, fp, f"seed-{m}")[1]["id"])
        wait_scored(c, srv.url, ids, timeout_s=300)


def _summary(windows: list[dict], lat: list[float], rows_after: dict) -> dict:
    a = np.asarray(lat) * 1000.0
    wall = sum(w["duration_s"] for w in windows)
    return {"requests": int(a.size), "requests_per_s": a.size / wall, "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()),
            "errors": sum(w["errors"] for w in windows), "uploads": sum(w["uploads"] for w in windows),
            "uploads_scored": sum(w["uploads_scored"] for w in windows),
            "upload_errors": [e for w in windows for e in w["upload_errors"]], "rows_after": rows_after,
            "windows_p99_ms": [w["p99_ms"] for w in windows]}


def _databases(tmp: Path) -> tuple[dict, dict]:
    """({name: server env}, {name: SQLite path}) of the fresh and the grown database."""
    envs, dbs = {}, {}
    for name in ("fresh", "grown"):
        data = tmp / name
        dbs[name] = data / "physreg.db"
        envs[name] = {"PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{dbs[name]}",
                      "PHYSREG_BROKER_URL": "", "PHYSREG_SUBMISSIONS_PER_DAY": "0",
                      "PHYSREG_TEAM_SUBMISSIONS_PER_DAY": "0", "PHYSREG_ACCESS_LOG": "0"}
    return envs, dbs


def _load_files(tmp: Path, bundles: dict) -> dict[str, list[tuple[str, Path]]]:
    """The writers' uploads: distinct small fields, round robin over the cases, alternately per database."""
    files: dict[str, list[tuple[str, Path]]] = {"fresh": [], "grown": []}
    for n in range(400):
        cid = f"growth-{n % N_CASES}"
        fp = tmp / f"load-{n}.npy"
        np.save(fp, (bundles[cid].inverse + np.float32(1e-4 * (n + 1))).astype(np.float32))
        files["fresh" if n % 2 == 0 else "grown"].append((cid, fp))
    return files


def _alternate(envs: dict, tmp: Path, token: str, files: dict, args) -> tuple[dict, dict]:
    """Both servers up at once; the mixed load alternates between them in windows. (windows, latencies) per name."""
    window = args.duration / args.rounds
    with Server(envs["fresh"], tmp / "server-fresh.log") as fresh, \
            Server(envs["grown"], tmp / "server-grown.log") as grown:
        servers = {"fresh": fresh, "grown": grown}
        windows = {name: [] for name in servers}
        lat = {name: [] for name in servers}
        for r in range(args.rounds):
            for name in (("fresh", "grown") if r % 2 == 0 else ("grown", "fresh")):
                chunk = files[name][r * 40:(r + 1) * 40]
                w = mixed_load(servers[name].url, token, chunk, window, args.readers)
                lat[name] += w.pop("latencies_s")
                windows[name].append(w)
                log.info("round %d %s: p99 %.1f ms, %.0f req/s", r, name, w["p99_ms"], w["requests_per_s"])
    return windows, lat


def _side_by_side(results: dict) -> dict:
    f, g = results["fresh"], results["grown"]
    return {"score_rows": [f["rows_after"]["scores"], g["rows_after"]["scores"]],
            "p99_ms": [f["p99_ms"], g["p99_ms"]], "p50_ms": [f["p50_ms"], g["p50_ms"]],
            "requests_per_s": [f["requests_per_s"], g["requests_per_s"]],
            "p99_grown_over_fresh": g["p99_ms"] / f["p99_ms"],
            "board_query_ms_grown": {k: v["median_ms"] for k, v in results["query_ms_grown"].items()}}


def main(argv: list[str] | None = None) -> dict:
    """Both phases side by side; writes the JSON report to ``--out`` (server logs beside it) and returns it."""
    from solver.bundle import write_bundle

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/leaderboard_growth.json")
    p.add_argument("--submissions", type=int, default=2500, help="scored submissions inserted for the grown database")
    p.add_argument("--duration", type=float, default=15.0, help="seconds of mixed load per database")
    p.add_argument("--rounds", type=int, default=5, help="alternating windows per database (same machine noise)")
    p.add_argument("--readers", type=int, default=4)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    results: dict = {"config": vars(args), "cpu_count": os.cpu_count(), "loadavg_at_start": os.getloadavg(),
                     "case_size": SIZE, "cases": N_CASES, "views": VIEWS,
                     "design": "two servers up at once, fresh and grown database; the load alternates between "
                               "them in windows, so both see the same machine noise"}
    with tempfile.TemporaryDirectory(prefix="physreg-growth-") as tmp:
        tmp = Path(tmp)
        envs, dbs = _databases(tmp)
        bundles = {}
        for k in range(N_CASES):
            cid = f"growth-{k}"
            bundles[cid] = make_case(SIZE, cid, SUITE, "public")
            write_bundle(tmp / "fresh" / "cases" / SUITE / f"{cid}.h5", bundles[cid])
        token = cli(envs["fresh"], "admin", "create-team", "growth").splitlines()[-1]
        _seed(envs["fresh"], tmp, token, bundles)
        shutil.copytree(tmp / "fresh", tmp / "grown")
        results["fresh_rows"] = counts(dbs["fresh"])
        results["grown_rows"] = grow(dbs["grown"], args.submissions)
        results["query_ms_grown"] = query_ms(dbs["grown"])
        windows, lat = _alternate(envs, tmp, token, _load_files(tmp, bundles), args)
        for name in windows:
            results[name] = _summary(windows[name], lat[name], counts(dbs[name]))
        logs = Path(args.out).with_suffix(".logs")
        logs.mkdir(parents=True, exist_ok=True)
        for f in tmp.glob("server-*.log"):
            shutil.copy(f, logs / f.name)
    results["side_by_side"] = _side_by_side(results)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=str))
    print(json.dumps(results["side_by_side"], indent=2))
    return results


if __name__ == "__main__":
    main()
