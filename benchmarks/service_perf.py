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
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import live
from .live import RssSampler, Server, cli, free_port, scoring_time_s, wait_scored
from .loadgen import CpuMeter, leaderboard_latency, leaderboard_phase, parse_wrk, wrk_latency
from .synthetic import make_case

# Re-exported: other benchmarks and tests import these from here.
__all__ = ["PELVIS_V1", "TARGETS", "CpuMeter", "PerfConfig", "RssSampler", "Server", "bare_interpolation_s", "cli",
           "free_port", "leaderboard_latency", "leaderboard_phase", "main", "make_case", "parse_wrk", "upload",
           "wait_scored", "wrk_latency"]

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


def upload(client, url: str, token: str, case_id: str, path: Path, method: str) -> tuple[float, dict]:
    """Upload the field file at ``path`` as an inverse field; (seconds the request took, the API's JSON)."""
    t0 = time.perf_counter()
    with open(path, "rb") as fh:
        r = live.upload(client, url, token, case_id, fh, method, filename=path.name, convention="inverse",
                        runtime_s="1.0")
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


def _config(argv: list[str] | None) -> tuple[PerfConfig, argparse.Namespace]:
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
    return cfg, args


def _write_cases(cfg: PerfConfig, data: Path) -> dict:
    """One hidden analytic case per size, and a public one of the largest size; {case_id: bundle} of the hidden."""
    from solver.bundle import write_bundle

    bundles = {}
    for size in cfg.sizes:
        cid = "perf-{}x{}x{}".format(*size)
        b = make_case(size, cid, "perf-hidden", "hidden")
        write_bundle(data / "cases" / "perf-hidden" / f"{cid}.h5", b)
        bundles[cid] = b
    pub = make_case(cfg.sizes[-1], "perf-public", "perf-public", "public")
    write_bundle(data / "cases" / "perf-public" / "perf-public.h5", pub)
    return bundles


def _field_files(cfg: PerfConfig, bundles: dict, big: str, tmp: Path) -> dict[str, list[Path]]:
    """Fields: exact inverse (+ a small distinct offset per upload so that none is a duplicate)."""
    files: dict[str, list[Path]] = {}
    for cid, b in list(bundles.items()) + [("perf-public", None)]:
        inv = (bundles[big] if b is None else b).inverse
        files[cid] = []
        for k in range(cfg.big_uploads if cid == big else cfg.uploads):
            fp = tmp / f"{cid}-{k}.npy"
            np.save(fp, (inv + np.float32(0.01 * k)).astype(np.float32))
            files[cid].append(fp)
    return files


def _upload_phase(env: dict, tmp: Path, token: str, files: dict[str, list[Path]], big: str) -> tuple[dict, dict]:
    """Phase 1: every upload with no worker in the server; MB/s and RSS growth of the big ones, and the ids."""
    import httpx

    up = {"file_MB": files[big][0].stat().st_size / 1e6, "runs": []}
    ids: dict[str, list[int]] = {}
    with Server({**env, "PHYSREG_EMBEDDED_WORKER": "false"}, tmp / "server-upload.log") as srv, \
            httpx.Client(timeout=120) as client:
        for cid in files:
            if cid not in (big, "perf-public"):
                ids[cid] = [upload(client, srv.url, token, cid, fp, f"exact-{k}")[1]["id"]
                            for k, fp in enumerate(files[cid])]
        ids[big] = []
        for k, fp in enumerate(files[big]):
            with RssSampler(srv.proc.pid) as rss:
                dt, body = upload(client, srv.url, token, big, fp, f"exact-{k}")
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
    return up, ids


def _scoring_rows(bundles: dict, ids: dict, done: dict) -> list[dict]:
    """Per hidden case: the API's scoring times against a bare interpolation of the same field."""
    rows = []
    for cid, b in bundles.items():
        times = [scoring_time_s(done[i]) for i in ids[cid]]
        warm = float(np.median(times[1:])) if len(times) > 1 else times[0]
        bare = bare_interpolation_s(b)
        rows.append({"case": cid, "voxels": b.grid.n_voxels, "score_s_first": times[0], "score_s_all": times,
                     "score_s_warm": warm, "bare_map_coordinates_s": bare, "ratio_warm_over_bare": warm / bare})
    return rows


def _scoring_and_board_phases(cfg: PerfConfig, env: dict, tmp: Path, bundles: dict, ids: dict, results: dict) -> None:
    """Phases 2 and 3: the embedded worker scores after a restart (its start-up sweep picks the uploads up),
    then the leaderboard under load on the same server."""
    import httpx

    with Server(env, tmp / "server-score.log") as srv, httpx.Client(timeout=60) as client:
        done = wait_scored(client, srv.url, [i for v in ids.values() for i in v])
        failed = {i: d["error"] for i, d in done.items() if d["status"] != "scored"}
        if failed:
            raise RuntimeError(f"scoring failed: {failed}")
        results["scoring"] = _scoring_rows(bundles, ids, done)
        results["scoring_public_with_diagnostics_s"] = [scoring_time_s(done[i]) for i in ids["perf-public"]]
        pub_scores = done[ids["perf-public"][0]]["scores"] or {}
        results["public_exact_inverse_eps_abs_mean_mm"] = pub_scores.get("domain", {}).get("eps_abs", {}).get("mean")
        results["diagnostic_warnings_on_exact_inverse"] = [done[i]["warnings"] for i in ids["perf-public"]]
        results["leaderboard"] = leaderboard_phase(srv.url, "perf-hidden", cfg, srv.proc.pid)


def main(argv: list[str] | None = None) -> dict:
    """Run the phases (or ``--only`` one), write the JSON report to ``--out`` and return it."""
    cfg, args = _config(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    results: dict = {"config": asdict(cfg), "targets": TARGETS, "cpu_count": os.cpu_count(),
                     "loadavg_at_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="physreg-perf-") as tmp:
        tmp = Path(tmp)
        data = tmp / "data"
        env = {"PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{data / 'physreg.db'}",
               "PHYSREG_BROKER_URL": "", "PHYSREG_SUBMISSIONS_PER_DAY": "0", "PHYSREG_TRUTH_CACHE_SIZE": "2"}
        bundles = _write_cases(cfg, data)
        big = "perf-{}x{}x{}".format(*cfg.sizes[-1])
        data.mkdir(exist_ok=True)
        token = cli(env, "admin", "create-team", "perf").splitlines()[-1]
        if args.only == "leaderboard":
            return _leaderboard_only(cfg, results, env, tmp, bundles, token)
        files = _field_files(cfg, bundles, big, tmp)
        results["upload"], ids = _upload_phase(env, tmp, token, files, big)
        _scoring_and_board_phases(cfg, env, tmp, bundles, ids, results)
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
        done = wait_scored(client, srv.url, ids, timeout_s=300)
        failed = {i: d["error"] for i, d in done.items() if d["status"] != "scored"}
        if failed:
            raise RuntimeError(f"scoring failed: {failed}")
        results["leaderboard"] = leaderboard_phase(srv.url, "perf-hidden", cfg, srv.proc.pid)
    return _finish(cfg, results)


if __name__ == "__main__":
    main()
    sys.exit(0)
