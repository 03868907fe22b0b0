"""Leaderboard load generators for benchmarks/service_perf.py: a closed loop of Python threads (one
httpx client each) and, when installed, ``wrk`` (C, epoll), each with the CPU time the server and the
load generator spent per request, which shows which side was the bottleneck."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np


def leaderboard_latency(url: str, suite: str, clients: int, per_client: int) -> dict:
    """``clients`` threads x ``per_client`` GETs of the prostate board, closed loop; latency ms and req/s."""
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


def leaderboard_phase(url: str, suite: str, cfg, server_pid: int) -> dict:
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
