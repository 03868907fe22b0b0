"""Service performance over HTTP: upload throughput and server RSS, scoring time against a bare
interpolation, leaderboard latency under 50 concurrent clients.

    python -m benchmarks.service_perf [--out results/service_perf.json] [--quick]

It starts the real server (``physreg serve`` = uvicorn, in a subprocess on a free loopback port,
with a temp DATA_DIR and SQLite), registers synthetic cases whose truth is an analytic affine map
(exact inverse), and talks to the server over HTTP only, like any participant.

Phases:
1. Uploads, with the embedded worker off so that only the upload path runs in the server:
   MB/s of a pelvis-v1-size float32 ``.npy`` field (160x160x96x3, 29.5 MB; validation included,
   since the route parses the field before it answers) and the server's RSS growth over the
   upload, sampled every 2 ms with psutil.
2. Scoring: the server restarts with its embedded worker, which scores the queued uploads.
   Time per submission = finished_at - started_at as the API reports it (claim, truth load,
   parse, convert, compose, every region and metric, store). The cases are hidden, so no
   diagnostics run (their cost is reported separately on one public case). Beside it, in this
   process, a bare ``scipy.ndimage.map_coordinates`` (order 1, 3 components) of the same field
   at the same points x + u(x).
3. Leaderboard, the same URL measured by two load generators, one after the other, against the same
   server: (a) 50 Python threads, one httpx client each, closed loop, a bounded number of GETs;
   (b) when ``wrk`` is installed (a C load generator: ``apt-get install wrk``), ``wrk`` with 50
   connections for a bounded time. Both share the machine's cores with the server; the Python
   client's 50 GIL-bound threads cost far more CPU per request than wrk does, so its figures
   measure the client as much as the server. Each figure carries the CPU ms per request that the
   server and the load generator spent during it, which shows which side was the bottleneck.
   The verdict uses wrk's p99 when wrk ran.

    python -m benchmarks.service_perf --only leaderboard   # phase 3 alone, on a few small scored cases
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parent.parent
PELVIS_V1 = (160, 160, 96)  # (X, Y, Z), 2.46 M voxels
TARGETS = {"score_s_2_5M": 1.5, "score_over_bare": 4.0, "upload_MBps": 200.0, "rss_growth_over_file": 2.0,
           "leaderboard_p99_ms": 50.0}


@dataclass
class PerfConfig:
    sizes: list = field(default_factory=lambda: [(80, 80, 48), (128, 128, 64), PELVIS_V1])
    uploads: int = 3
    big_uploads: int = 6  # the pelvis-v1-size case: more repeats, the figures that matter
    clients: int = 50
    requests_per_client: int = 20
    wrk_threads: int = 2
    wrk_duration_s: int = 10
    out: str = "results/service_perf.json"


# -- synthetic cases ---------------------------------------------------------------

def make_case(size, case_id: str, suite: str, visibility: str):
    """An analytic case: u = A x + t (its inverse is exact and affine), a few labelled organs."""
    from solver.bundle import CaseBundle
    from solver.grid import Grid

    grid = Grid(size=size, spacing=(1.5, 1.5, 2.0), origin=(-0.75 * size[0], -0.75 * size[1], -1.0 * size[2]))
    A = np.array([[0.03, 0.01, 0.0], [-0.01, 0.02, 0.005], [0.0, 0.004, -0.025]])
    t = np.array([1.5, -2.0, 0.8])
    x = grid.voxel_centers(np.float32)
    u = (x @ A.T.astype(np.float32) + t.astype(np.float32)).astype(np.float32)
    M = np.linalg.inv(np.eye(3) + A)
    w = (x @ (M - np.eye(3)).T.astype(np.float32) - (M @ t).astype(np.float32)).astype(np.float32)
    r = np.linalg.norm(x / (0.5 * np.asarray(grid.size) * np.asarray(grid.spacing)), axis=-1)
    labels = np.where(r < 0.9, 1, 0).astype(np.uint8)
    for lid, centre, rad in ((3, (0.0, 0.1, 0.0), 0.2), (4, (0.0, -0.3, 0.1), 0.25), (5, (0.0, 0.45, 0.0), 0.15)):
        labels[np.linalg.norm(x / (0.5 * np.asarray(grid.size) * np.asarray(grid.spacing)) - centre, axis=-1) < rad] = lid
    del x, r
    return CaseBundle(case_id=case_id, suite=suite, grid=grid,
                      labels_table={0: "outside", 1: "soft_tissue", 3: "prostate", 4: "bladder", 5: "rectum"},
                      reference_image=labels.astype(np.float32) * 40.0, reference_labels=labels,
                      deformed_image=labels.astype(np.float32) * 40.0, deformed_labels=labels.copy(),
                      forward=u, inverse=w, valid=labels > 0,
                      scene={"suite": suite, "case_id": case_id, "split": "test", "visibility": visibility,
                             "load": {"kind": "affine", "scale": 1.0}},
                      stats={"analytic": "affine"}, solver_version="benchmark",
                      mesh_nodes=np.zeros((4, 3)), mesh_tets=np.array([[0, 1, 2, 3]]), mesh_material=np.array([1]),
                      mesh_displacement=np.zeros((4, 3)), mesh_constrained=np.array([0]),
                      mesh_loaded=np.array([], int),
                      material_table={"1": {"name": "soft_tissue", "E_kPa": 10.0, "nu": 0.45}})


# -- the server --------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, env: dict, log_path: Path):
        self.env, self.log_path = env, log_path
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "Server":
        import httpx

        with open(self.log_path, "ab") as logf:
            self.proc = subprocess.Popen([sys.executable, "-m", "physreg", "serve", "--host", "127.0.0.1",
                                          "--port", str(self.port), "--no-demo"], cwd=REPO,
                                         env={**os.environ, **self.env}, stdout=logf, stderr=subprocess.STDOUT)
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}); see {self.log_path}")
            try:
                if httpx.get(self.url + "/healthz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("server did not become ready in 120 s")

    def __exit__(self, *exc):
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class RssSampler:
    """Peak RSS of a process, sampled in a thread."""

    def __init__(self, pid: int, interval_s: float = 0.002):
        import psutil

        self.proc, self.interval_s = psutil.Process(pid), interval_s
        self.peak = self.base = self.proc.memory_info().rss
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(self.interval_s)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)


def _cli(env: dict, *args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "physreg", *args], cwd=REPO, env={**os.environ, **env},
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()


def upload(client, url: str, token: str, case_id: str, path: Path, method: str) -> tuple[float, dict]:
    t0 = time.perf_counter()
    with open(path, "rb") as fh:
        r = client.post(f"{url}/api/v1/cases/{case_id}/submissions", headers={"Authorization": f"Bearer {token}"},
                        files={"field": (path.name, fh, "application/octet-stream")},
                        data={"method": method, "convention": "inverse", "runtime_s": "1.0"})
    dt = time.perf_counter() - t0
    if r.status_code not in (200, 202):
        raise RuntimeError(f"upload of {path.name} to {case_id} failed: {r.status_code} {r.text[:300]}")
    return dt, r.json()


def bare_interpolation_s(bundle, repeats: int = 3) -> float:
    """map_coordinates (order 1, 3 components) of the inverse field at x + u(x): the floor of any scorer."""
    from scipy import ndimage

    grid = bundle.grid
    x = grid.voxel_centers() + bundle.forward
    idx = grid.physical_to_index(x.reshape(-1, 3))[:, ::-1].T.copy()
    del x
    w = bundle.inverse
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for c in range(3):
            ndimage.map_coordinates(w[..., c], idx, order=1, mode="nearest", prefilter=False)
        best = min(best, time.perf_counter() - t0)
    return best


def leaderboard_latency(url: str, suite: str, clients: int, per_client: int) -> dict:
    import httpx

    def one_client(_):
        out = []
        with httpx.Client(timeout=30) as c:
            c.get(f"{url}/api/v1/leaderboard", params={"suite": suite})  # connect + warm
            for _ in range(per_client):
                t0 = time.perf_counter()
                r = c.get(f"{url}/api/v1/leaderboard",
                          params={"suite": suite, "region": "prostate", "metric": "eps_abs_mean"})
                out.append(time.perf_counter() - t0)
                r.raise_for_status()
        return out

    barrier_start = time.perf_counter()
    with ThreadPoolExecutor(clients) as ex:
        lat = np.concatenate([np.asarray(v) for v in ex.map(one_client, range(clients))]) * 1000.0
    wall = time.perf_counter() - barrier_start
    return {"clients": clients, "requests": int(lat.size), "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()), "throughput_rps": lat.size / wall}


_WRK_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1000.0, "m": 60000.0}


def _wrk_ms(text: str) -> float:
    m = re.fullmatch(r"([0-9.]+)(us|ms|s|m)", text)
    if m is None:
        raise ValueError(f"unparsed wrk duration {text!r}")
    return float(m.group(1)) * _WRK_UNITS[m.group(2)]


def parse_wrk(out: str) -> dict:
    """The figures of ``wrk --latency`` output (latency percentiles, totals, errors)."""
    pct = {int(a): _wrk_ms(b) for a, b in re.findall(r"^\s+(50|75|90|99)%\s+(\S+)\s*$", out, re.M)}
    lat = re.search(r"^\s+Latency\s+(\S+)\s+(\S+)\s+(\S+)", out, re.M)
    total = re.search(r"^\s+(\d+) requests in ([0-9.]+)(\w+)", out, re.M)
    rps = re.search(r"^Requests/sec:\s+([0-9.]+)", out, re.M)
    if len(pct) != 4 or lat is None or total is None or rps is None:
        raise ValueError("unparsed wrk output:\n" + out)
    sock = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    return {"requests": int(total.group(1)), "p50_ms": pct[50], "p75_ms": pct[75], "p90_ms": pct[90],
            "p99_ms": pct[99], "mean_ms": _wrk_ms(lat.group(1)), "max_ms": _wrk_ms(lat.group(3)),
            "throughput_rps": float(rps.group(1)),
            "socket_errors": sum(int(x) for x in sock.groups()) if sock else 0,
            "non_2xx": int(non2xx.group(1)) if non2xx else 0}


def wrk_latency(url: str, clients: int, threads: int, duration_s: int) -> dict | None:
    """``wrk`` (C, epoll, closed loop like the Python client) against one URL; None without wrk."""
    exe = shutil.which("wrk")
    if exe is None:
        return None
    cmd = [exe, f"-t{threads}", f"-c{clients}", f"-d{duration_s}s", "--timeout", "10s", "--latency", url]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 60, check=True).stdout
    res = {"clients": clients, "threads": threads, "duration_s": duration_s, **parse_wrk(out)}
    if res["socket_errors"] or res["non_2xx"]:
        raise RuntimeError(f"wrk saw errors, its figures are not latencies of good responses:\n{out}")
    return res


class CpuMeter:
    """CPU seconds spent during a block by the server (psutil), this process (the Python client's
    threads) and finished child processes (wrk)."""

    def __init__(self, server_pid: int):
        import psutil

        self.server = psutil.Process(server_pid)

    def _now(self) -> tuple[float, float, float]:
        import resource

        st = self.server.cpu_times()
        ch = resource.getrusage(resource.RUSAGE_CHILDREN)
        return st.user + st.system, time.process_time(), ch.ru_utime + ch.ru_stime

    def __enter__(self):
        self.t0 = self._now()
        return self

    def __exit__(self, *exc):
        s, me, ch = (b - a for a, b in zip(self.t0, self._now()))
        self.server_s, self.python_client_s, self.child_s = s, me, ch


def _with_cpu(res: dict, meter: CpuMeter, client_s: float) -> dict:
    n = res["requests"]
    return {**res, "server_cpu_ms_per_request": 1000.0 * meter.server_s / n,
            "client_cpu_ms_per_request": 1000.0 * client_s / n}


def leaderboard_phase(url: str, suite: str, cfg: "PerfConfig", server_pid: int) -> dict:
    """One URL, measured by the Python client (1 and N threads) and, when installed, by wrk (N connections),
    with the CPU time the server and the load generator spent per request."""
    import httpx

    params = {"suite": suite, "region": "prostate", "metric": "eps_abs_mean"}
    full = str(httpx.URL(f"{url}/api/v1/leaderboard", params=params))
    out = {"url_path": full[len(url):], "cpu_count": os.cpu_count()}
    with CpuMeter(server_pid) as m:
        res = leaderboard_latency(url, suite, 1, 50)
    out["python_client_single"] = _with_cpu(res, m, m.python_client_s)
    with CpuMeter(server_pid) as m:
        res = leaderboard_latency(url, suite, cfg.clients, cfg.requests_per_client)
    out["python_client"] = _with_cpu(res, m, m.python_client_s)
    with CpuMeter(server_pid) as m:
        w = wrk_latency(full, cfg.clients, cfg.wrk_threads, cfg.wrk_duration_s)
    out["wrk"] = _with_cpu(w, m, m.child_s) if w is not None else {"skipped": "wrk not installed (apt-get install wrk)"}
    out["note"] = ("python_client: N GIL-bound Python threads (httpx) on the same cores as the server, so its "
                   "latency includes the client's own CPU time and GIL queueing (compare client_cpu_ms_per_request "
                   "with server_cpu_ms_per_request); wrk: a C load generator with N connections. Same server, "
                   "same URL, run one after the other.")
    return out


def _wait_scored(client, url: str, ids: list[int], timeout_s: float = 600) -> dict[int, dict]:
    """Poll gently: the embedded worker shares the server process (and its GIL) with these GETs."""
    done: dict[int, dict] = {}
    t_end = time.monotonic() + timeout_s
    while len(done) < len(ids) and time.monotonic() < t_end:
        for sid in ids:
            if sid in done:
                continue
            s = client.get(f"{url}/api/v1/submissions/{sid}").json()
            if s["status"] not in ("scored", "failed"):
                break  # scored in id order: the rest are not done either
            done[sid] = s
        time.sleep(1.0)
    if len(done) < len(ids):
        raise RuntimeError(f"only {len(done)} of {len(ids)} submissions finished in {timeout_s:.0f} s")
    return done


def _duration(sub: dict) -> float:
    from datetime import datetime

    return (datetime.fromisoformat(sub["finished_at"]) - datetime.fromisoformat(sub["started_at"])).total_seconds()


def main(argv: list[str] | None = None) -> dict:
    import httpx

    from solver.bundle import write_bundle

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=PerfConfig.out)
    p.add_argument("--quick", action="store_true", help="small grids only (a smoke run, not the figures)")
    p.add_argument("--only", choices=["leaderboard"], default=None,
                   help="run one phase alone: leaderboard = a few small scored cases, then phase 3 (about 1 min)")
    args = p.parse_args(argv)
    cfg = PerfConfig(out=args.out)
    if args.quick:
        cfg = PerfConfig(sizes=[(32, 32, 24), (48, 48, 32)], uploads=2, big_uploads=3, clients=8, requests_per_client=5,
                         wrk_duration_s=3, out=args.out)
    elif args.only == "leaderboard":
        # The board's content does not depend on the grid size: small cases keep the set-up short.
        cfg = PerfConfig(sizes=[(32, 32, 24), (36, 36, 24), (40, 40, 28)], uploads=2, big_uploads=2, out=args.out)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    results: dict = {"config": asdict(cfg), "targets": TARGETS, "cpu_count": os.cpu_count(),
                     "loadavg_at_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="physreg-perf-") as tmp:
        tmp = Path(tmp)
        data = tmp / "data"
        env = {"PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{data / 'physreg.db'}",
               "PHYSREG_BROKER_URL": "", "PHYSREG_SUBMISSIONS_PER_DAY": "0", "PHYSREG_TRUTH_CACHE_SIZE": "2"}
        bundles = {}
        for size in cfg.sizes:
            cid = "perf-{}x{}x{}".format(*size)
            b = make_case(size, cid, "perf-hidden", "hidden")
            write_bundle(data / "cases" / "perf-hidden" / f"{cid}.h5", b)
            bundles[cid] = b
        big = "perf-{}x{}x{}".format(*cfg.sizes[-1])
        pub = make_case(cfg.sizes[-1], "perf-public", "perf-public", "public")
        write_bundle(data / "cases" / "perf-public" / "perf-public.h5", pub)
        del pub
        data.mkdir(exist_ok=True)
        token = _cli(env, "admin", "create-team", "perf").splitlines()[-1]
        if args.only == "leaderboard":
            return _leaderboard_only(cfg, results, env, tmp, bundles, token)

        # Fields: exact inverse (+ a small distinct offset per upload so that none is a duplicate).
        files: dict[str, list[Path]] = {}
        for cid, b in list(bundles.items()) + [("perf-public", None)]:
            inv = (bundles[big] if b is None else b).inverse
            files[cid] = []
            for k in range(cfg.big_uploads if cid == big else cfg.uploads):
                fp = tmp / f"{cid}-{k}.npy"
                np.save(fp, (inv + np.float32(0.01 * k)).astype(np.float32))
                files[cid].append(fp)

        # Phase 1: uploads, no worker in the server.
        up = {"file_MB": files[big][0].stat().st_size / 1e6, "runs": []}
        ids: dict[str, list[int]] = {}
        with Server({**env, "PHYSREG_EMBEDDED_WORKER": "false"}, tmp / "server-upload.log") as srv, \
                httpx.Client(timeout=120) as client:
            for cid in bundles:
                if cid == big:
                    continue
                ids[cid] = [upload(client, srv.url, token, cid, fp, "exact")[1]["id"] for fp in files[cid]]
            ids[big] = []
            for k, fp in enumerate(files[big]):
                with RssSampler(srv.proc.pid) as rss:
                    dt, body = upload(client, srv.url, token, big, fp, "exact")
                ids[big].append(body["id"])
                up["runs"].append({"seconds": dt, "MBps": fp.stat().st_size / 1e6 / dt,
                                   "rss_base_MB": rss.base / 1e6, "rss_growth_MB": (rss.peak - rss.base) / 1e6,
                                   "rss_growth_over_file": (rss.peak - rss.base) / fp.stat().st_size})
            ids["perf-public"] = [upload(client, srv.url, token, "perf-public", fp, "exact")[1]["id"]
                                  for fp in files["perf-public"][:2]]
        warm = up["runs"][1:] or up["runs"]
        up["MBps_median"] = float(np.median([r["MBps"] for r in warm]))
        up["rss_growth_over_file_max"] = float(max(r["rss_growth_over_file"] for r in up["runs"]))
        up["note"] = "MB/s: median without the first upload (imports); RSS: max over all uploads (later ones " \
            "reuse memory the allocator kept from the first)"
        results["upload"] = up

        # Phase 2: scoring by the embedded worker after a restart (its start-up sweep picks them up).
        with Server(env, tmp / "server-score.log") as srv, httpx.Client(timeout=60) as client:
            all_ids = [i for v in ids.values() for i in v]
            done = _wait_scored(client, srv.url, all_ids)
            failed = {i: d["error"] for i, d in done.items() if d["status"] != "scored"}
            if failed:
                raise RuntimeError(f"scoring failed: {failed}")
            scoring = []
            for cid, b in bundles.items():
                times = [_duration(done[i]) for i in ids[cid]]
                bare = bare_interpolation_s(b)
                scoring.append({"case": cid, "voxels": b.grid.n_voxels, "score_s_first": times[0],
                                "score_s_all": times,
                                "score_s_warm": float(np.median(times[1:])) if len(times) > 1 else times[0],
                                "bare_map_coordinates_s": bare,
                                "ratio_warm_over_bare": (float(np.median(times[1:])) if len(times) > 1 else times[0]) / bare})
            results["scoring"] = scoring
            pub_times = [_duration(done[i]) for i in ids["perf-public"]]
            results["scoring_public_with_diagnostics_s"] = pub_times
            pub_scores = done[ids["perf-public"][0]]["scores"] or {}
            results["public_exact_inverse_eps_abs_mean_mm"] = pub_scores.get("domain", {}).get("eps_abs", {}).get("mean")
            results["diagnostic_warnings_on_exact_inverse"] = [done[i]["warnings"] for i in ids["perf-public"]]
            results["leaderboard"] = leaderboard_phase(srv.url, "perf-hidden", cfg, srv.proc.pid)
    big_row = results["scoring"][-1]
    results["verdict"] = {
        "score_s_2_5M": big_row["score_s_warm"] <= TARGETS["score_s_2_5M"],
        "score_over_bare": big_row["ratio_warm_over_bare"] <= TARGETS["score_over_bare"],
        "upload_MBps": results["upload"]["MBps_median"] >= TARGETS["upload_MBps"],
        "rss_growth_over_file": results["upload"]["rss_growth_over_file_max"] <= TARGETS["rss_growth_over_file"],
    }
    return _finish(cfg, results)


def _leaderboard_verdict(board: dict) -> dict:
    """p99 against the target, from wrk when it ran (the Python client's p99 includes its own CPU time)."""
    src = "wrk" if "p99_ms" in board["wrk"] else "python_client"
    return {"leaderboard_p99_ms": board[src]["p99_ms"] <= TARGETS["leaderboard_p99_ms"],
            "leaderboard_p99_measured_by": src}


def _finish(cfg: PerfConfig, results: dict) -> dict:
    results["loadavg_at_end"] = os.getloadavg()
    results.setdefault("verdict", {}).update(_leaderboard_verdict(results["leaderboard"]))
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=str))
    log.info("wrote %s", out)
    summary = {k: results[k] for k in ("scoring", "leaderboard", "verdict") if k in results}
    if "upload" in results:
        summary = {"upload": {k: v for k, v in results["upload"].items() if k != "runs"}, **summary}
    print(json.dumps(summary, indent=2, default=str))
    return results


def _leaderboard_only(cfg: PerfConfig, results: dict, env: dict, tmp: Path, bundles: dict, token: str) -> dict:
    """Upload and score a few small fields (embedded worker), then phase 3 on the same server."""
    import httpx

    results["only"] = "leaderboard"
    with Server(env, tmp / "server-leaderboard.log") as srv, httpx.Client(timeout=60) as client:
        ids = []
        for cid, b in bundles.items():
            for k in range(cfg.uploads):
                fp = tmp / f"{cid}-{k}.npy"
                np.save(fp, (b.inverse + np.float32(0.01 * k)).astype(np.float32))
                ids.append(upload(client, srv.url, token, cid, fp, f"exact-{k}")[1]["id"])
        done = _wait_scored(client, srv.url, ids, timeout_s=300)
        failed = {i: d["error"] for i, d in done.items() if d["status"] != "scored"}
        if failed:
            raise RuntimeError(f"scoring failed: {failed}")
        results["leaderboard"] = leaderboard_phase(srv.url, "perf-hidden", cfg, srv.proc.pid)
    return _finish(cfg, results)


if __name__ == "__main__":
    main()
    sys.exit(0)
