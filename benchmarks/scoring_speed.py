"""Scoring speed, the numpy path and the compiled one side by side, then a sustained upload load.

    python -m benchmarks.scoring_speed [--repeats 7] [--size 160x160x96] [--out results/scoring_speed.json]
    python -m benchmarks.scoring_speed --sustained [--rate 20] [--duration 60] [--size 48x36x44]
    python -m benchmarks.scoring_speed --smoke        # both, small sizes (a check that it runs, not figures)

Speed (default): a synthetic case of the given grid (service_perf.make_case: an affine truth with an
exact inverse and labelled organs; 160x160x96 = 2.46 M voxels, the pelvis-v1 grid) is registered in a
real server (``physreg serve`` in a subprocess, SQLite, temp data dir). N float32 ``.npy`` uploads of the
exact inverse plus a distinct small offset each are queued with the worker off, then the server restarts
with its embedded worker, once with ``PHYSREG_KERNELS=numpy`` and once with the compiled kernels. Time per
submission = finished_at - started_at as the API reports it: the whole scoring (claim, parse, convert,
compose, Jacobian, label warp, every region and metric, store), the truth already cached after the first
(which is reported apart: it also loads the bundle and builds the region masks). Beside it, in this
process, ``score_field`` alone on both paths and a bare ``map_coordinates`` of the same composition.

Sustained (``--sustained``): one server with its default embedded worker (process mode, as ``physreg
serve`` runs it) and pelvis-quick-sized cases; an open-loop client uploads at ``--rate`` per second for
``--duration`` s, round-robin over the cases. Reported: accepted, scored, the backlog (queue depth from
/metrics) every second, and p50/p95 latency from acceptance (created_at) to scored (finished_at).
"""
from __future__ import annotations

import argparse
import io
import json
import logging
import os
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.live import Server, cli, scoring_time_s, wait_scored
from benchmarks.service_perf import PELVIS_V1, upload
from benchmarks.synthetic import make_case

log = logging.getLogger(__name__)
QUICK = (48, 36, 44)  # pelvis-quick's grid (X, Y, Z)


def _size(text: str) -> tuple[int, int, int]:
    return tuple(int(s) for s in text.lower().split("x"))


def _env(data: Path, **extra) -> dict:
    return {"PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{data / 'physreg.db'}",
            "PHYSREG_BROKER_URL": "", "PHYSREG_SUBMISSIONS_PER_DAY": "0", "PHYSREG_TEAM_SUBMISSIONS_PER_DAY": "0",
            **extra}


def _spread(xs) -> dict:
    xs = np.asarray(xs, float)
    return {"median": float(np.median(xs)), "min": float(xs.min()), "max": float(xs.max()),
            "p25": float(np.percentile(xs, 25)), "p75": float(np.percentile(xs, 75)), "n": int(xs.size)}


def _cases(data: Path, size, n: int, suite: str = "speed") -> list:
    from solver.bundle import write_bundle

    out = []
    for k in range(n):
        cid = f"{suite}-{k}"
        b = make_case(size, cid, suite, "hidden")
        write_bundle(data / "cases" / suite / f"{cid}.h5", b)
        out.append(b)
    return out


def in_process(bundle, repeats: int) -> dict:
    """score_field alone on both paths (truth cached) and a bare map_coordinates, in this process."""
    from benchmarks.service_perf import bare_interpolation_s
    from solver.scoring import CaseTruth, score_field

    truth = CaseTruth(grid=bundle.grid, forward=bundle.forward, inverse=bundle.inverse, valid=bundle.valid,
                      reference_labels=bundle.reference_labels, deformed_labels=bundle.deformed_labels,
                      labels_table=bundle.labels_table)
    field = bundle.inverse + np.float32(0.01)
    out, scores = {}, {}
    for kernels in ("numpy", "numba"):
        scores[kernels] = score_field(truth, field, kernels=kernels)  # regions, layouts, compilation
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            score_field(truth, field, kernels=kernels)
            ts.append(time.perf_counter() - t0)
        out[f"score_field_{kernels}_s"] = _spread(ts)
    out["bare_map_coordinates_s"] = bare_interpolation_s(bundle)
    a, c = scores["numpy"], scores["numba"]
    out["max_abs_score_difference"] = max(abs(a[r][m][k] - c[r][m][k]) for r in a for m in a[r] for k in a[r][m]
                                          if a[r][m][k] is not None and c[r][m][k] is not None)
    return out


def speed(size, repeats: int, tmp: Path) -> dict:
    """The whole scoring per upload by the service's worker, numpy path then compiled path."""
    import httpx

    data = tmp / "data"
    (b,) = _cases(data, size, 1)
    cid = b.case_id
    res: dict = {"grid_xyz": list(size), "voxels": b.grid.n_voxels, "uploads_per_path": repeats}
    for kernels in ("numpy", "numba"):
        env = _env(data, PHYSREG_KERNELS=kernels)
        if kernels == "numpy":
            token = cli(env, "admin", "create-team", "speed").splitlines()[-1]
        with Server({**env, "PHYSREG_EMBEDDED_WORKER": "false"}, tmp / f"upload-{kernels}.log") as srv, \
                httpx.Client(timeout=300) as client:
            ids = []
            for k in range(repeats + 1):
                buf = tmp / f"f-{kernels}-{k}.npy"
                np.save(buf, (b.inverse + np.float32(1e-3 * (k + 1))).astype(np.float32))
                # hidden case: one submission per method and case, so one method per upload
                ids.append(upload(client, srv.url, token, cid, buf, f"exact-{k}-{kernels}")[1]["id"])
                buf.unlink()
        with Server(env, tmp / f"score-{kernels}.log") as srv, httpx.Client(timeout=60) as client:
            done = wait_scored(client, srv.url, ids, timeout_s=1800)
        bad = {i: d["error"] for i, d in done.items() if d["status"] != "scored"}
        if bad:
            raise RuntimeError(f"scoring failed: {bad}")
        times = [scoring_time_s(done[i]) for i in ids]
        res[kernels] = {"first_s": times[0], "warm_s": _spread(times[1:]), "all_s": times}
    res["speedup_warm_median"] = res["numpy"]["warm_s"]["median"] / res["numba"]["warm_s"]["median"]
    res["in_process"] = in_process(b, repeats)
    return res


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _queue_depth(client, url: str) -> float | None:
    try:
        for line in client.get(f"{url}/metrics").text.splitlines():
            if line.startswith("physreg_queue_depth"):
                return float(line.split()[-1])
    except Exception:  # noqa: BLE001 - a missed sample is recorded as None
        return None
    return None


def _load_run(srv, token: str, cases: list, rate: float, duration_s: float, workers: int) -> tuple[list, list]:
    """Open-loop uploads at ``rate``/s; returns (accepted ids, per-second samples)."""
    import httpx

    fields = [(c.case_id, c.inverse) for c in cases]
    accepted, errors, samples = [], [], []
    lock = threading.Lock()
    local = threading.local()

    def one(k: int) -> None:
        client = getattr(local, "c", None) or httpx.Client(timeout=60)
        local.c = client
        cid, inv = fields[k % len(fields)]
        body = _npy_bytes((inv + np.float32(1e-4 * (k + 1))).astype(np.float32))
        try:
            r = client.post(f"{srv.url}/api/v1/cases/{cid}/submissions", headers={"Authorization": f"Bearer {token}"},
                            files={"field": ("f.npy", body, "application/octet-stream")},
                            data={"method": f"load-{k}", "convention": "inverse"})
            ok = r.status_code in (200, 202)
        except httpx.HTTPError as exc:
            ok, r = False, exc
        with lock:
            (accepted if ok else errors).append(r.json()["id"] if ok else str(r)[:200])

    t0 = time.monotonic()
    with ThreadPoolExecutor(workers) as pool, httpx.Client(timeout=10) as mon:
        k, next_sample = 0, t0
        while time.monotonic() - t0 < duration_s:
            now = time.monotonic()
            while k < int((now - t0) * rate) + 1 and k < int(duration_s * rate):
                pool.submit(one, k)
                k += 1
            if now >= next_sample:
                samples.append({"t_s": round(now - t0, 2), "sent": k, "accepted": len(accepted),
                                "queue_depth": _queue_depth(mon, srv.url)})
                next_sample += 1.0
            time.sleep(0.005)
    return accepted, errors, samples


def sustained(size, rate: float, duration_s: float, n_cases: int, tmp: Path, workers: int = 8) -> dict:
    """One server, its default embedded worker, ``rate`` uploads/s for ``duration_s``."""
    import httpx

    data = tmp / "data-load"
    cases = _cases(data, size, n_cases, suite="load")
    env = _env(data, PHYSREG_TRUTH_CACHE_SIZE=str(max(2, n_cases)))
    token = cli(env, "admin", "create-team", "load").splitlines()[-1]
    with Server(env, tmp / "server-load.log") as srv:
        time.sleep(3.0)  # the worker's child starts and warms its kernels
        t0 = time.monotonic()
        accepted, errors, samples = _load_run(srv, token, cases, rate, duration_s, workers)
        t_sent = time.monotonic() - t0
        drain = []
        with httpx.Client(timeout=30) as client:
            while True:
                q = _queue_depth(client, srv.url)
                drain.append({"t_s": round(time.monotonic() - t0, 2), "queue_depth": q})
                if not q or time.monotonic() - t0 > duration_s + 600:
                    break
                time.sleep(1.0)
            subs = [client.get(f"{srv.url}/api/v1/submissions/{i}").json() for i in accepted]
    from datetime import datetime

    scored = [s for s in subs if s["status"] == "scored"]
    lat = [(datetime.fromisoformat(s["finished_at"]) - datetime.fromisoformat(s["created_at"])).total_seconds()
           for s in scored]
    score_s = [scoring_time_s(s) for s in scored]
    in_window = sum(1 for s, l in zip(scored, lat) if l is not None)
    return {"grid_xyz": list(size), "voxels": int(np.prod(size)), "rate_per_s": rate, "duration_s": duration_s,
            "cases": n_cases, "sent_s": t_sent, "sent": int(duration_s * rate), "accepted": len(accepted),
            "upload_errors": errors[:10], "n_upload_errors": len(errors), "scored": len(scored),
            "failed": sum(1 for s in subs if s["status"] == "failed"),
            "latency_s": {"p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95)),
                          "max": float(max(lat))} if lat else None,
            "score_s": _spread(score_s) if score_s else None, "scored_checked": in_window,
            "backlog": samples, "drain": drain,
            "kept_up": bool(lat) and len(scored) == len(accepted) and float(np.percentile(lat, 95)) < 5.0}


def main(argv: list[str] | None = None) -> dict:
    """Run the speed (default), sustained or smoke benchmark; merge its part into ``--out``; return all parts."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/scoring_speed.json")
    p.add_argument("--size", type=_size, default=None, help="grid X x Y x Z (speed: 160x160x96; sustained: 48x36x44)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--sustained", action="store_true", help="the sustained-load run instead of the speed run")
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--cases", type=int, default=2)
    p.add_argument("--smoke", action="store_true", help="both runs at small sizes: a check, not figures")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    meta = {"cpu_count": os.cpu_count(), "loadavg_at_start": os.getloadavg(),
            "numba_threads": os.environ.get("NUMBA_NUM_THREADS", "default (cores)")}
    with tempfile.TemporaryDirectory(prefix="physreg-speed-") as tmp:
        tmp = Path(tmp)
        if args.smoke:
            results["smoke"] = {"speed": speed((24, 20, 16), 2, tmp),
                                "sustained": sustained((24, 20, 16), 5.0, 5.0, 2, tmp), **meta}
        elif args.sustained:
            results["sustained"] = {**sustained(args.size or QUICK, args.rate, args.duration, args.cases, tmp), **meta}
        else:
            results["speed"] = {**speed(args.size or PELVIS_V1, args.repeats, tmp), **meta}
    for part in results.values():
        part["loadavg_at_end"] = part.get("loadavg_at_end") or os.getloadavg()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    log.info("wrote %s", out)
    return results


if __name__ == "__main__":
    main()
