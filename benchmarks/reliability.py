"""RELIABILITY.md: faults injected, load at a fresh and a grown database, inputs tried, and the
hidden-suite policy, measured on this machine in one run.

    python -m benchmarks.reliability --out RELIABILITY.md [--quick]     # also: make reliability

Everything runs on loopback against real processes (``physreg serve``, ``physreg worker``), each
lab with its own data dir and SQLite database (the default deployment); Celery scenarios use the
Redis on 127.0.0.1:6379 when it answers and are reported as skipped otherwise. Every loop is
bounded by a count or a deadline. The inputs section runs the malformed-input test modules with
pytest's ``--junitxml`` and counts their cases, so it stays true as cases are added.
"""
from __future__ import annotations

import argparse
import logging
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections import Counter, defaultdict
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from . import reliability_faults as faults
from .faultkit import REPO
from .reliability_load import grow, mixed_load
from .reliability_report import render

log = logging.getLogger(__name__)

# Test modules whose cases are malformed, hostile or valid inputs (globs; absent ones are skipped).
INPUT_TESTS = ("tests/service/test_ingest*.py", "tests/service/test_malformed*.py", "tests/service/test_inputs*.py",
               "tests/service/test_bad_input*.py", "tests/service/test_http*.py", "tests/service/test_names*.py",
               "tests/service/test_limits*.py", "tests/service/test_security*.py", "tests/service/test_property*.py",
               "tests/service/test_openapi*.py", "tests/service/test_api.py")
# Test modules that run differential probes against hidden suites.
POLICY_TESTS = ("tests/service/test_hidden_policy*.py",)
FAULT_CASE = (80, 80, 48)  # 307k voxels: scoring lasts long enough to be caught mid-score
LOAD_CASE = (32, 32, 24)


@dataclass
class Config:
    child_kills: int = 5
    api_kills: int = 3
    upload_kills: int = 3
    worker_kills: int = 2
    load_s: float = 20.0
    clients: int = 8
    grown_submissions: int = 2400


QUICK = Config(child_kills=2, api_kills=1, upload_kills=1, worker_kills=1, load_s=5.0, clients=4,
               grown_submissions=300)


def machine() -> dict:
    """Host, CPU, cores, RAM (GB), OS, Python, commit and load average, for the report."""
    import psutil

    cpu = ""
    try:
        cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                    if ln.startswith("model name")), "")
    except OSError:
        pass
    commit = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    return {"host": platform.node(), "cpu": cpu or platform.processor(), "cores": os.cpu_count(),
            "ram_gb": round(psutil.virtual_memory().total / 2**30, 1), "os": platform.platform(),
            "python": platform.python_version(), "commit": commit, "loadavg": [round(x, 2) for x in os.getloadavg()]}


def _case(tmp: Path, size, case_id: str, suite: str):
    from solver.bundle import write_bundle

    from .service_perf import make_case

    b = make_case(size, case_id, suite, "public")
    return write_bundle(tmp / f"{case_id}.h5", b), b.inverse


def run_faults(tmp: Path, cfg: Config) -> list[dict]:
    """Run the fault-injection scenarios (kills, cut uploads, backlog, broker down) against lab servers; one result
    dict each."""
    bundle, inv = _case(tmp, FAULT_CASE, "rel-fault", "rel-fault")

    def lab(**env):
        return faults.Lab.make(tmp, bundle, "rel-fault", "rel-fault", inv, **env)

    out = []
    steps = [("scoring child SIGKILL", lambda: faults.scoring_child_kills(lab(), cfg.child_kills)),
             ("API SIGKILL", lambda: faults.api_kills(lab(), cfg.api_kills)),
             ("upload cut", lambda: faults.upload_kills(lab(), cfg.upload_kills)),
             ("backlog", lambda: faults.queue_full(lab()))]
    if faults.redis_available():
        steps += [("broker down", lambda: faults.broker_down(lab())),
                  ("worker SIGKILL", lambda: faults.worker_kills(lab(), cfg.worker_kills))]
    else:
        out.append({"name": "broker down, Celery worker SIGKILL", "skipped": f"no Redis at {faults.REDIS_URL}"})
    for name, step in steps:
        log.info("fault scenario: %s", name)
        t = time.monotonic()
        res = step()
        res["wall_s"] = round(time.monotonic() - t, 1)
        log.info("  %s", res)
        out.append(res)
    return out


def run_load(tmp: Path, cfg: Config) -> dict:
    """Run the mixed load on a fresh and a grown database; one result dict per phase."""
    bundle, inv = _case(tmp, LOAD_CASE, "rel-load", "rel-load")
    lab = faults.Lab.make(tmp, bundle, "rel-load", "rel-load", inv)
    res = {}
    for phase in ("fresh", "grown"):
        if phase == "grown":
            res["growth"] = grow(lab.env["PHYSREG_DATABASE_URL"], cfg.grown_submissions)
        server = lab.server(f"load-{phase}").start()
        try:
            log.info("mixed load, %s database", phase)
            res[phase] = mixed_load(server, lab, "rel-load", cfg.load_s, cfg.clients)
        finally:
            server.stop()
        log.info("  %s", {k: v for k, v in res[phase].items() if k != "rss_mb"})
    return res


def run_tests(tmp: Path, globs: tuple[str, ...], name: str) -> dict:
    """Run the test modules matching ``globs`` with --junitxml; count cases per module and outcome."""
    mods = sorted({str(p.relative_to(REPO)) for g in globs for p in REPO.glob(g)})
    if not mods:
        return {"modules": [], "per_module": {}, "pytest_exit": None, "wall_s": 0.0, "tail": []}
    xml = tmp / f"{name}.xml"
    t = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
                           *mods], cwd=REPO, capture_output=True, text=True)
    per: dict[str, Counter] = defaultdict(Counter)
    for case in ET.parse(xml).getroot().iter("testcase"):
        mod = case.get("classname", "").rsplit(".", 1)[-1] if "." in case.get("classname", "") else case.get("classname")
        kinds = [c.tag for c in case]
        outcome = ("failed" if {"failure", "error"} & set(kinds) else "skipped" if "skipped" in kinds else "passed")
        per[mod][outcome] += 1
    return {"modules": mods, "per_module": {m: dict(c) for m, c in sorted(per.items())},
            "pytest_exit": proc.returncode, "wall_s": round(time.monotonic() - t, 1),
            "tail": proc.stdout.strip().splitlines()[-1:] if proc.stdout else []}


def hidden_policy_anchor() -> tuple[str, str] | None:
    """(heading, GitHub anchor) of the README section on the hidden-suite policy, if it exists."""
    for line in (REPO / "README.md").read_text().splitlines():
        m = re.match(r"^#+\s+(.*)$", line)
        if m and re.search(r"hidden", m.group(1), re.I) and re.search(r"polic|probe|ladder", m.group(1), re.I):
            title = m.group(1).strip()
            anchor = re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")
            return title, anchor
    return None


def main(argv: list[str] | None = None) -> int:
    """Run the reliability suite and write RELIABILITY.md and its JSON; returns the exit code."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="RELIABILITY.md")
    p.add_argument("--quick", action="store_true", help="fewer faults and a short load (a smoke run)")
    p.add_argument("--skip-inputs", action="store_true", help="do not run the input test modules")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    cfg = QUICK if args.quick else Config()
    started = datetime.now(timezone.utc)
    t0 = time.monotonic()
    report = {"started": started.strftime("%Y-%m-%d %H:%M UTC"), "machine": machine(), "config": cfg.__dict__,
              "quick": args.quick}
    with tempfile.TemporaryDirectory(prefix="physreg-rel-") as tmp:
        tmp = Path(tmp)
        report["faults"] = run_faults(tmp, cfg)
        report["load"] = run_load(tmp, cfg)
        report["inputs"] = None if args.skip_inputs else run_tests(tmp, INPUT_TESTS, "inputs")
        report["policy_tests"] = None if args.skip_inputs else run_tests(tmp, POLICY_TESTS, "policy")
    report["hidden_policy"] = hidden_policy_anchor()
    report["wall_s"] = round(time.monotonic() - t0, 1)
    Path(args.out).write_text(render(report))
    log.info("wrote %s in %.0f s", args.out, report["wall_s"])
    lost = sum(f.get("lost", 0) for f in report["faults"]) + sum(report["load"][k]["lost"] for k in ("fresh", "grown"))
    return 1 if lost else 0


if __name__ == "__main__":
    sys.exit(main())
