"""How often do the upload diagnostics cry wolf, and how often do they catch a wrong reading?

For every public case of a built suite and every reference method (``benchmarks.methods``), the
method registers the case (fixed = deformed image, moving = reference image: an inverse-convention
field), its field is written as a NIfTI file the way ITK writes it, and four uploads go to the
service's dry run (``POST /api/v1/validate``, over HTTP like any participant):

- correct: the field declared as it is (inverse, lps, mm). Any warning is a false alarm;
- declared forward, negated (the field times -1), declared frame=ras: wrong readings. A warning
  is a catch; a warning naming the mistake (convention_suspected, sign_flip_suspected,
  frame_suspected) or saying the reading is worse than doing nothing is a right catch.

The zero field (``identity``) reads the same every way: it counts for false alarms only.

    python -m benchmarks.diagnostics_rates --data-dir ./data --suite pelvis-quick \\
        --out results/diagnostics_rates.json

Without ``--url`` it starts ``physreg serve --no-demo`` over ``--data-dir`` with a throw-away
SQLite database and a team made by ``physreg admin create-team``, and stops it at the end.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from .client import Client

WRONG = {"declared forward": ({"convention": "forward"}, False, "convention_suspected"),
         "negated": ({}, True, "sign_flip_suspected"),
         "declared frame=ras": ({"frame": "ras"}, False, "frame_suspected")}
METHODS = ("identity", "demons", "diffeomorphic-demons", "symmetric-demons", "fluid-like-demons", "level-set",
           "viscous-fluid")


@contextlib.contextmanager
def local_server(data_dir: Path):
    """``physreg serve --no-demo`` over data_dir on a free port, a fresh database; yields (url, token)."""
    with tempfile.TemporaryDirectory(prefix="physreg-rates-") as tmp:
        env = {**os.environ, "PHYSREG_DATA_DIR": str(data_dir), "PHYSREG_BROKER_URL": "",
               "PHYSREG_DATABASE_URL": f"sqlite:///{tmp}/rates.db"}
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        log = open(Path(tmp) / "serve.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "physreg", "serve", "--no-demo", "--port", str(port)],
                                env=env, stdout=log, stderr=subprocess.STDOUT)
        url = f"http://127.0.0.1:{port}"
        try:
            t_end = time.monotonic() + 300
            while True:
                with contextlib.suppress(httpx.HTTPError):
                    if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                        break
                if proc.poll() is not None or time.monotonic() > t_end:
                    raise RuntimeError("physreg serve did not start: " + (Path(tmp) / "serve.log").read_text()[-2000:])
                time.sleep(0.5)
            out = subprocess.run([sys.executable, "-m", "physreg", "admin", "create-team", "rates"], env=env,
                                 capture_output=True, text=True, check=True).stdout
            yield url, re.search(r"prb_\S+", out).group(0)
        finally:
            proc.terminate()
            proc.wait(timeout=60)
            log.close()


def _write(field_img, arr: np.ndarray, path: Path) -> Path:
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(arr.astype(np.float32), isVector=True)
    img.CopyInformation(field_img)
    sitk.WriteImage(img, str(path))
    return path


def _one(client: Client, case_id: str, path: Path, form: dict) -> dict:
    rep = client.validate(case_id, path, **form)
    d = rep["diagnostics"]
    return {"codes": [w["code"] for w in rep["warnings"]], "declared_eps": d["declared_eps_abs_mean"],
            "zero_eps": d["zero_field_eps_abs_mean"],
            "best_reading": min(d["readings"], key=lambda r: r["eps_abs_mean"])["reading"],
            "best_eps": min(r["eps_abs_mean"] for r in d["readings"])}


def run_case(client: Client, bundle: Path, methods, workdir: Path) -> list[dict]:
    """The four uploads of every method on one case; one record per (method, reading)."""
    import SimpleITK as sitk

    from . import methods as registry
    from .local import LocalCase

    case = LocalCase.open(bundle)
    out = []
    for name in methods:
        res = registry.run(name, case.reference, case.deformed)
        arr = sitk.GetArrayFromImage(res.field).astype(np.float64)
        plain = _write(res.field, arr, workdir / f"{name}.nii.gz")
        neg = _write(res.field, -arr, workdir / f"{name}-neg.nii.gz")
        rec = {"case_id": case.case_id, "method": name, "runtime_s": res.runtime_s}
        out.append({**rec, "reading": "correct", **_one(client, case.case_id, plain, {})})
        for how, (form, negate, code) in WRONG.items():
            r = _one(client, case.case_id, neg if negate else plain, form)
            r["right"] = code in r["codes"] or "worse_than_zero" in r["codes"]
            out.append({**rec, "reading": how, "expected_code": code, **r})
    return out


def summarize(records: list[dict]) -> dict:
    """False-alarm rate on correct uploads, catch rates on the wrong readings (per reading and overall)."""
    correct = [r for r in records if r["reading"] == "correct"]
    alarms = [r for r in correct if r["codes"]]
    wrong = [r for r in records if r["reading"] != "correct" and r["method"] != "identity"]
    per = {}
    for how in WRONG:
        rs = [r for r in wrong if r["reading"] == how]
        per[how] = {"n": len(rs), "caught": sum(bool(r["codes"]) for r in rs), "right": sum(r["right"] for r in rs),
                    "worse_than_zero": sum("worse_than_zero" in r["codes"] for r in rs)}
    return {"correct_uploads": len(correct), "false_alarms": len(alarms),
            "false_alarm_rate": len(alarms) / len(correct) if correct else None,
            "false_alarm_details": [{k: r[k] for k in ("case_id", "method", "codes", "declared_eps", "zero_eps",
                                                         "best_reading", "best_eps")} for r in alarms],
            "wrong_uploads": len(wrong), "caught": sum(bool(r["codes"]) for r in wrong),
            "catch_rate": sum(bool(r["codes"]) for r in wrong) / len(wrong) if wrong else None,
            "right_catch_rate": sum(r["right"] for r in wrong) / len(wrong) if wrong else None,
            "missed": [{k: r[k] for k in ("case_id", "method", "reading", "declared_eps", "zero_eps", "best_reading",
                                          "best_eps")} for r in wrong if not r["codes"]],
            "per_reading": per}


def main(argv: list[str] | None = None) -> int:
    """Run the diagnostics rates benchmark and write its results file; returns the exit code."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", default=os.environ.get("PHYSREG_DATA_DIR", "data"), help="holds cases/<suite>/")
    p.add_argument("--suite", default="pelvis-quick")
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated (default %(default)s)")
    p.add_argument("--max-cases", type=int, default=None, help="the first N public cases only")
    p.add_argument("--url", default=None, help="a running service (with --token); default: start one")
    p.add_argument("--token", default=os.environ.get("PHYSREG_TOKEN"))
    p.add_argument("--out", default="results/diagnostics_rates.json")
    args = p.parse_args(argv)
    from .local import suite_cases

    bundles = suite_cases(args.data_dir, args.suite)[: args.max_cases]
    if not bundles:
        print(f"no bundles under {args.data_dir}/cases/{args.suite}; run physreg build-suite first", file=sys.stderr)
        return 2
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    t0 = time.perf_counter()
    with (contextlib.nullcontext((args.url, args.token)) if args.url else local_server(Path(args.data_dir))) as (url, tok), \
            tempfile.TemporaryDirectory() as work:
        client = Client(url, tok, timeout_s=600)
        records = []
        for b in bundles:
            records += run_case(client, b, methods, Path(work))
            print(f"{b.stem}: {len(records)} uploads so far", file=sys.stderr)
    result = {"suite": args.suite, "cases": [b.stem for b in bundles], "methods": methods,
              "rule": "warn when another reading is >= 1.5x better (and 0.05 mm) or the declared reading is worse "
                      "than the zero field, over valid voxels with true |u| > 0.5 mm",
              "wall_s": time.perf_counter() - t0, "load_avg": os.getloadavg(), "summary": summarize(records),
              "records": records}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    s = result["summary"]
    print(f"false alarms: {s['false_alarms']} of {s['correct_uploads']} correct uploads; caught "
          f"{s['caught']} of {s['wrong_uploads']} wrong readings ({s['right_catch_rate']:.0%} named right); "
          f"{args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
