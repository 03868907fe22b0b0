"""Stability where methods fail: error against load magnitude (the suite's ladder ×0.5, ×1, ×2, ×4
and beyond, while the FEM stays valid) and against added image noise, per method.

    python -m benchmarks.experiments.stability [--suite pelvis-quick] [--beyond 6 8] [--noise 0 10 25 50 100 200]

Failure (issue 8): prostate ε_abs > 50 % of the prostate's mean |u|, or folding > 1 % of the domain's
voxels, or a non-finite field; a method that raises or times out fails with its reason. Reported per
method: the smallest magnitude at which it fails. Cases beyond ×4 are built into
``<out>/cases/<suite>-beyond`` (never into the served data dir); a case whose FEM build fails ends
the ladder there, and that is reported too.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from .common import FAIL_FOLD, FAIL_REL, case_id, ensure_cases, failure, trial, write_json

METHODS = ("demons", "diffeomorphic-demons", "level-set", "viscous-fluid", "fluid-like-demons")


def ladder_cases(suite: str, data_dir: str, out: Path, beyond: list[float]) -> tuple[list, list]:
    """[(scale, bundle)] of the load ladder, and [(scale, reason)] of builds that failed beyond it."""
    from solver.pipeline import build_case, bundle_path
    from solver.suites import suite_scenes
    ids = {0.5: case_id(suite, 0, "ladder-x0.5"), 1.0: case_id(suite, 0, "exp1"),
           2.0: case_id(suite, 0, "ladder-x2"), 4.0: case_id(suite, 0, "ladder-x4")}
    bundles = ensure_cases(data_dir, suite, list(ids.values()))
    rungs = [(s, bundles[cid]) for s, cid in ids.items()]
    top = next(sc for sc in suite_scenes(suite) if sc.case_id == ids[4.0])  # the x4 draw, scaled further
    invalid = []
    for s in beyond:
        sc = top.model_copy(update={"case_id": case_id(suite, 0, f"ladder-x{s:g}"), "suite": f"{suite}-beyond",
                                    "name": f"{top.name} x{s:g}",
                                    "load": top.load.model_copy(update={"scale": top.load.scale * s / 4.0}),
                                    "tags": {**top.tags, "ladder_scale": s}})
        path = bundle_path(out / "cases", sc)
        try:
            if not path.exists():
                build_case(sc, out / "cases", progress=False)
            rungs.append((s, path))
        except Exception as exc:  # the FEM is no longer valid here: the ladder ends
            invalid.append((s, f"{type(exc).__name__}: {exc}"))
            break
    return rungs, invalid


def limits(rows: list[dict]) -> dict:
    """``breaks_at``: the first failing magnitude above a passing one (the stability limit), with its
    reason; ``failing``: every failing magnitude (low rungs can fail too: with sub-voxel motion the
    relative criterion is strict); ``first_pass``: the smallest passing magnitude."""
    rows = sorted(rows, key=lambda r: r["magnitude"])
    passed = [r["magnitude"] for r in rows if not r["failure"]]
    out = {"failing": [r["magnitude"] for r in rows if r["failure"]], "first_pass": passed[0] if passed else None,
           "breaks_at": None, "reason": None}
    for r in rows:
        if r["failure"] and passed and r["magnitude"] > passed[0]:
            out["breaks_at"], out["reason"] = r["magnitude"], r["failure"]
            break
    return out


def plot(results: dict, path: Path) -> None:
    """Plot prostate ε_abs / mean |u| against load scale and added noise (σ, HU), failures marked, into ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, kind, xlabel in ((axes[0], "load", "load scale (× exp1)"), (axes[1], "noise", "added noise σ (HU)")):
        for i, m in enumerate(METHODS):
            rows = sorted(results[kind].get(m, []), key=lambda r: r["magnitude"])
            xs = [r["magnitude"] for r in rows if r.get("rel") is not None]
            ys = [r["rel"] for r in rows if r.get("rel") is not None]
            line, = ax.plot(xs, ys, "o-", label=m, color=plt.cm.tab10.colors[i])
            for r in rows:
                if r["failure"]:
                    ax.scatter([r["magnitude"]], [r["rel"] if r.get("rel") is not None else FAIL_REL * 2],
                               marker="x", s=90, color=line.get_color(), zorder=5)
        ax.axhline(FAIL_REL, color="r", ls="--", lw=1, label=f"failure: ε_abs > {FAIL_REL:.0%} of mean |u|")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("prostate ε_abs / mean |u| (x: failed)")
        ax.set_yscale("log")
        if kind == "load":
            ax.set_xscale("log", base=2)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"stability (failure also: folding > {100 * FAIL_FOLD:.0f}%, non-finite, raised, timed out)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _row(rec: dict, magnitude: float) -> dict:
    p = (rec.get("scores") or {}).get("prostate")
    return {"magnitude": magnitude, "status": rec["status"], "failure": failure(rec), "runtime_s": rec.get("runtime_s"),
            "eps_abs": p["eps_abs_mean"] if p else None, "truth_disp": p["truth_disp_mean"] if p else None,
            "rel": p["eps_abs_mean"] / p["truth_disp_mean"] if p and p["truth_disp_mean"] else None,
            "fold": ((rec.get("scores") or {}).get("domain") or {}).get("fold_fraction")}


def finish(report: dict, out: Path) -> None:
    """Limits per method, JSON, PNG and Markdown from the raw results."""
    results = report["results"]
    report["limits"] = {kind: {m: limits(rows) for m, rows in results[kind].items()} for kind in results}
    write_json(out / "stability.json", report)
    plot(results, out / "stability.png")
    lines = ["| method | load: breaks at | load: failing rungs | noise σ (HU): breaks at | noise: failing rungs |",
             "|---|---|---|---|---|"]
    for m in results["load"]:
        cells = []
        for kind in ("load", "noise"):
            lim = report["limits"][kind].get(m, {})
            top = max(r["magnitude"] for r in results[kind][m])
            cells.append(f"{lim['breaks_at']:g} ({lim['reason']})" if lim.get("breaks_at") is not None
                         else "fails at every rung" if lim.get("first_pass") is None else f"not up to {top:g}")
            cells.append(", ".join(f"{x:g}" for x in lim.get("failing", [])) or "none")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    if report.get("fem_invalid_beyond"):
        lines.append(f"\nFEM build failed beyond the ladder: {report['fem_invalid_beyond']}")
    (out / "stability.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv=None) -> int:
    """Run the load-ladder and noise stability experiment and write its results under ``--out``; returns the exit code."""
    from ..ci_reference import CI_METHODS
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="pelvis-quick")
    ap.add_argument("--data-dir", default=os.environ.get("PHYSREG_DATA_DIR", "./data"))
    ap.add_argument("--beyond", type=float, nargs="*", default=[6.0, 8.0], help="load scales beyond ×4 to build")
    ap.add_argument("--noise", type=float, nargs="*", default=[0.0, 10.0, 25.0, 50.0, 100.0, 200.0],
                    help="noise σ (HU) added to the deformed image of exp1")
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--out", default="results")
    ap.add_argument("--replot", default=None, help="only recompute limits, chart and table from this stability.json")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.replot:
        import json
        finish(json.loads(Path(args.replot).read_text()), out)
        return 0
    rungs, invalid = ladder_cases(args.suite, args.data_dir, out, args.beyond)
    exp1 = dict(rungs)[1.0]
    results = {"load": {}, "noise": {}}
    for m in args.methods:
        params = CI_METHODS.get(m, {})
        for s, bundle in rungs:
            rec = trial(bundle, m, params, timeout_s=args.timeout)
            results["load"].setdefault(m, []).append(_row(rec, s) | {"case": rec["case"], "reason": rec.get("reason")})
            print(f"load x{s:g} {m}: {results['load'][m][-1]}", flush=True)
        for sd in args.noise:
            rec = trial(exp1, m, params, timeout_s=args.timeout, noise_sd=sd, seed=int(sd))
            results["noise"].setdefault(m, []).append(_row(rec, sd) | {"reason": rec.get("reason")})
            print(f"noise {sd:g} {m}: {results['noise'][m][-1]}", flush=True)
    report = {"suite": args.suite, "failure_definition": {
        "prostate_rel": FAIL_REL, "fold_fraction": FAIL_FOLD, "non_finite": True, "raised_or_timeout": True},
        "fem_invalid_beyond": invalid, "results": results, "ladder": [s for s, _ in rungs]}
    finish(report, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
