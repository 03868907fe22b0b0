"""CI scoring job: the reference methods scored over HTTP by a live service, gated.

    python -m benchmarks.ci_reference                 # make ci-reference
    python -m benchmarks.ci_reference --update-baseline   # rewrite benchmarks/baselines/pelvis-quick.json

Starts ``physreg serve`` (embedded default: SQLite + in-process worker) on a free loopback
port with a temporary data dir, builds ``pelvis-quick``'s public split (or reuses bundles in ``--cases-dir``
that are newer than every solver/ source file), creates a team with ``physreg admin``,
submits identity, demons, level-set, viscous fluid and fluid-like demons on every public case
over HTTP, waits for every score and prints the leaderboard. It fails when

- a submission is not scored (or a method raised);
- identity's ε_abs differs from mean |u| by more than 1 % (prostate and domain, each case);
- a reference method's suite-mean prostate ε_abs does not beat identity's;
- a score drifts from the committed baseline by more than max(ABS_TOL_MM, REL_TOL × baseline),
  or the cases differ from the baseline's (then regenerate it, in its own reviewed commit).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import live

REPO = Path(__file__).resolve().parents[1]
SUITE = "pelvis-quick"
BASELINE = Path(__file__).resolve().parent / "baselines" / f"{SUITE}.json"
ABS_TOL_MM, REL_TOL = 0.02, 0.05
IDENTITY_TOL = 0.01
REGIONS = ("prostate", "domain")
# pelvis-quick's public split (15 cases, each solved with the model it needs) took about 10 min on this 2-core host
# beside another job; CI allows 90 min in all, tests included
BUILD_TIMEOUT_S = 3000
# The gate's methods and parameters (non-default settings are stated on the board with each method).
CI_METHODS: dict[str, dict] = {
    "identity": {},
    "demons": {"iterations": 60, "levels": 3, "sigma": 1.5, "image_sigma": 1.0},
    "level-set": {"iterations": 60, "levels": 3, "sigma": 1.5},
    "viscous-fluid": {"iterations": 60, "levels": 3},
    "fluid-like-demons": {"iterations": 60, "levels": 3, "update_sigma": 3.0},
}


def _physreg(env: dict, *args: str, **kw) -> subprocess.CompletedProcess:
    return live.run_physreg(env, *args, **kw)


def ensure_suite(cases_dir: Path, rebuild: bool) -> tuple[Path, str]:
    """Bundles of the suite's public split in ``cases_dir`` (the gate scores public cases only; a hidden
    split found there is served too); built when absent or older than any solver/ source.
    Returns (cases_dir, "reused" | "built")."""
    public = sorted((cases_dir / SUITE).glob("*.h5"))
    newest_src = max(p.stat().st_mtime for p in (REPO / "solver").rglob("*.py"))
    fresh = public and min(p.stat().st_mtime for p in public) > newest_src
    if fresh and not rebuild:
        return cases_dir, "reused"
    env = {**os.environ, "PHYSREG_DATA_DIR": str(cases_dir.parent)}
    r = _physreg(env, "build-suite", SUITE, "--public-only", "--out", str(cases_dir), "--force", "--json",
                 timeout=BUILD_TIMEOUT_S)
    if r.returncode != 0:
        raise SystemExit(f"build-suite {SUITE} failed:\n{r.stderr[-3000:]}")
    return cases_dir, "built"


class Service(live.Server):
    """``physreg serve`` (SQLite, embedded worker) on a free loopback port, with its own data dir."""

    def __init__(self, data_dir: Path):
        self.data_dir = data_dir
        env = {"PHYSREG_DATA_DIR": str(data_dir), "PHYSREG_DATABASE_URL": f"sqlite:///{data_dir}/physreg.db",
               "PHYSREG_BROKER_URL": ""}
        super().__init__(env, data_dir / "serve.log", timeout_s=180.0)

    def start(self, timeout_s: float | None = None) -> "Service":
        """Launch and wait for /healthz; SystemExit (pointing at serve.log) when it does not come up."""
        try:
            return super().start(timeout_s)
        except RuntimeError as exc:
            raise SystemExit(f"physreg serve did not come up ({exc}); see {self.data_dir}/serve.log") from None

    def create_team(self, name: str) -> str:
        """A new team's API token, from ``physreg admin create-team``."""
        r = _physreg(self.env, "admin", "create-team", name, timeout=120)
        m = re.search(r"prb_\S+", r.stdout)
        if r.returncode != 0 or not m:
            raise SystemExit(f"admin create-team failed: {r.stderr}")
        return m.group(0)


def submit_all(client, cache: Path) -> tuple[dict, list]:
    """Run every CI method on every public case; submit without waiting, then wait for all."""
    from .reference import run_reference
    runs, subs = {}, []
    for method, params in CI_METHODS.items():
        t0 = time.perf_counter()
        out = run_reference(client, method, params, suite=SUITE, name=method, cache=cache, wait=False)
        out["wall_s"] = time.perf_counter() - t0
        runs[method] = out
        print(f"{method}: {len(out['submissions'])} submitted, {len(out['errors'])} failed, "
              f"{out['wall_s']:.1f} s", flush=True)
    for method, out in runs.items():
        out["submissions"] = [client.wait(s["id"], timeout_s=900) for s in out["submissions"]]
        subs += out["submissions"]
    return runs, subs


def summarize(runs: dict) -> dict:
    """{method: {"params", "cases": {case: {region: {eps_abs, truth_disp}}}, "mean": {region: eps_abs}}}."""
    out = {}
    for method, run in runs.items():
        cases = {}
        for s in run["submissions"]:
            sc = s.get("scores") or {}
            cases[s["case_id"]] = {r: {"eps_abs": sc[r]["eps_abs"]["mean"], "truth_disp": sc[r]["truth_disp"]["mean"],
                                       "fold_fraction": sc[r].get("fold_fraction", {}).get("mean")}
                                   for r in REGIONS if r in sc}
        means = {r: sum(c[r]["eps_abs"] for c in cases.values()) / len(cases) for r in REGIONS
                 if cases and all(r in c for c in cases.values())}
        runtimes = [s.get("runtime_s_measured") or s.get("runtime_s") or 0.0 for s in run["submissions"]]
        out[method] = {"params": run["params"], "cases": cases, "mean": means,
                       "mean_runtime_s": sum(runtimes) / len(runtimes) if runtimes else None}
    return out


def check(summary: dict, runs: dict, baseline: dict | None) -> list[str]:
    """The gate's failures, as sentences."""
    fails = []
    for method, run in runs.items():
        fails += [f"{method}: {e['case_id']}: {e['error']}" for e in run["errors"]]
        fails += [f"{method}: submission {s['id']} ({s['case_id']}) is {s['status']}: {s.get('error')}"
                  for s in run["submissions"] if s["status"] != "scored"]
    for case, regions in summary["identity"]["cases"].items():
        for r, v in regions.items():
            if abs(v["eps_abs"] - v["truth_disp"]) > IDENTITY_TOL * v["truth_disp"]:
                fails.append(f"identity {case} {r}: eps_abs {v['eps_abs']:.4f} differs from mean |u| "
                             f"{v['truth_disp']:.4f} by more than {IDENTITY_TOL:.0%}")
    ident = summary["identity"]["mean"].get("prostate")
    for method, s in summary.items():
        if method != "identity" and not (s["mean"].get("prostate", float("inf")) < ident):
            fails.append(f"{method}: prostate eps_abs {s['mean'].get('prostate')} does not beat identity {ident:.4f}")
    if baseline is not None:
        fails += drift(summary, baseline)
    return fails


def drift(summary: dict, baseline: dict) -> list[str]:
    """Failures where a score moved from the baseline by more than max(ABS_TOL_MM, REL_TOL x baseline), or the cases changed."""
    fails = []
    for method, s in summary.items():
        b = baseline["methods"].get(method)
        if b is None:
            fails.append(f"{method}: not in the baseline (regenerate it with --update-baseline)")
            continue
        if b["params"] != s["params"] or set(b["cases"]) != set(s["cases"]):
            fails.append(f"{method}: parameters or case set differ from the baseline's (regenerate it)")
            continue
        for case, regions in s["cases"].items():
            for r, v in regions.items():
                bv = b["cases"][case][r]
                if abs(bv["truth_disp"] - v["truth_disp"]) > 1e-3 * max(bv["truth_disp"], 1e-6):
                    fails.append(f"{case}: the case changed since the baseline (mean |u| {r} {bv['truth_disp']:.4f} -> "
                                 f"{v['truth_disp']:.4f}); regenerate the baseline")
                    break
                tol = max(ABS_TOL_MM, REL_TOL * bv["eps_abs"])
                if abs(v["eps_abs"] - bv["eps_abs"]) > tol:
                    fails.append(f"{method} {case} {r}: eps_abs {v['eps_abs']:.4f} drifted from baseline "
                                 f"{bv['eps_abs']:.4f} (tolerance {tol:.4f} mm)")
    return fails


def table(client) -> str:
    """The service's own leaderboard, prostate and domain ε_abs mean(std), as it ranks them."""
    lines = []
    for region in REGIONS:
        board = client.leaderboard(SUITE, region=region, metric="eps_abs")
        lines.append(f"\n{SUITE} leaderboard, {region} eps_abs mean(std) mm over {board['n_cases']} cases")
        lines.append(f"{'rank':>4}  {'method':<22} {'eps_abs':>16} {'cases':>6} {'runtime s':>10}")
        for row in board["rows"]:
            rt = row.get("mean_runtime_s")
            lines.append(f"{row['rank'] or '-':>4}  {row['method']:<22} {row['display']:>16} "
                         f"{row['cases_scored']:>6} {'' if rt is None else f'{rt:.2f}':>10}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """The CI scoring gate (see the module doc); writes ``--out`` JSON and returns the exit code, 1 on any failure."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases-dir", default=os.environ.get("PHYSREG_CI_CASES", "data/cases"),
                    help="where pelvis-quick bundles are reused from or built into (default %(default)s)")
    ap.add_argument("--rebuild", action="store_true", help="rebuild the suite even if fresh bundles exist")
    ap.add_argument("--update-baseline", action="store_true", help=f"rewrite {BASELINE.name} from this run")
    ap.add_argument("--out", default="results/ci-reference.json", help="JSON report (default %(default)s)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    cases_dir, how = ensure_suite(Path(args.cases_dir).resolve(), args.rebuild)
    t_build = time.perf_counter() - t0
    print(f"{SUITE}: {how} in {cases_dir} ({t_build:.0f} s)", flush=True)
    from .client import Client
    with tempfile.TemporaryDirectory(prefix="physreg-ci-") as tmp:
        data = Path(tmp)
        (data / "cases").mkdir()
        for d in (SUITE, f"{SUITE}-test"):
            if (cases_dir / d).exists():
                shutil.copytree(cases_dir / d, data / "cases" / d)
        with Service(data) as svc:
            client = Client(svc.url, svc.create_team("ci-reference"))
            runs, _ = submit_all(client, data / "download-cache")
            summary = summarize(runs)
            print(table(client))
    baseline = None if args.update_baseline or not BASELINE.exists() else json.loads(BASELINE.read_text())
    fails = check(summary, runs, baseline)
    if baseline is None and not args.update_baseline:
        fails.append(f"no baseline {BASELINE}; create it with --update-baseline")
    total = time.perf_counter() - t0
    dev = max((abs(v["eps_abs"] - v["truth_disp"]) / v["truth_disp"] for c in summary["identity"]["cases"].values()
               for v in c.values() if v["truth_disp"]), default=float("nan"))
    print(f"identity: largest |eps_abs - mean |u|| / mean |u| over cases and regions = {dev:.2e} "
          f"(limit {IDENTITY_TOL:.0%})")
    report = {"identity_max_rel_deviation": dev, "suite": SUITE, "cases": how, "build_s": t_build, "total_s": total, "methods": summary,
              "tolerance": {"abs_mm": ABS_TOL_MM, "rel": REL_TOL, "identity_rel": IDENTITY_TOL}, "failures": fails}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1, sort_keys=True))
    if args.update_baseline and not [f for f in fails if "drift" not in f]:
        BASELINE.parent.mkdir(parents=True, exist_ok=True)
        BASELINE.write_text(json.dumps({"suite": SUITE, "tolerance": report["tolerance"], "methods": {
            m: {k: s[k] for k in ("params", "cases", "mean")} for m, s in summary.items()}}, indent=1, sort_keys=True)
            + "\n")
        print(f"baseline written: {BASELINE}")
    print(f"\nci-reference: {len(fails)} failure(s), {total:.0f} s in all (report {args.out})")
    for f in fails:
        print(f"FAIL {f}")
    return 1 if fails else 0


if __name__ == "__main__":
    sys.exit(main())
