"""Speed against accuracy: each method over a grid of its settings (iterations, pyramid levels,
smoothing σ), runtime on x against ε_abs in the prostate and over the domain on y, log-log,
the Pareto front marked, and the service leaderboard's declared runtimes on the same chart.

    python -m benchmarks.experiments.speed_accuracy [--suite pelvis-quick] [--case ID ...] [--quick]
        [--url URL | --ci-report ci_reference.json] [--out results] [--replot results/speed_accuracy.json]

Better-direction of each axis comes from ``solver.scoring.METRICS`` (ε_abs: lower is better;
runtime: lower is better). ``--url`` adds the live leaderboard's methods as stars.
"""
from __future__ import annotations

import argparse
import itertools
import os
from pathlib import Path

from .common import case_id, ensure_cases, trial, write_json


def grid(quick: bool = False) -> list[tuple[str, dict]]:
    """(method, params) of the sweep; ``quick`` keeps a corner of it."""
    its = (20, 60) if quick else (20, 60, 150)
    levels = (1, 3)
    out = [("identity", {})]
    for it, lv, s in itertools.product(its, levels, (1.0, 2.0)):
        out.append(("demons", {"iterations": it, "levels": lv, "sigma": s}))
        out.append(("level-set", {"iterations": it, "levels": lv, "sigma": s}))
    for it, lv, s in itertools.product(its, levels, (1.5, 3.0)):
        out.append(("fluid-like-demons", {"iterations": it, "levels": lv, "update_sigma": s}))
    for it, lv, st in itertools.product(its, levels, (0.25, 0.5)):
        out.append(("viscous-fluid", {"iterations": it, "levels": lv, "max_step": st}))
    for it in its:
        out.append(("diffeomorphic-demons", {"iterations": it, "levels": 3}))
        out.append(("symmetric-demons", {"iterations": it, "levels": 3}))
    out.append(("ants-syn", {"reg_iterations": (40, 20, 0)}))   # ANTsPy's own default, for contrast
    out.append(("ants-syn", {}))                                 # (100, 70, 50), CC
    out.append(("elastix-bspline", {"iterations": 250}))
    out.append(("elastix-bspline", {"grid_spacing_mm": 8.0}))
    return out


def pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the non-dominated points, both coordinates lower-is-better, sorted by x."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], float("inf")
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def _sign(metric: str) -> float:
    from solver.scoring import METRICS
    return 1.0 if METRICS[metric].better == "lower" else -1.0


def leaderboard_points(url: str, suite: str) -> list[dict]:
    """Methods of the live board with a declared runtime: {method, runtime_s, prostate, domain}."""
    from ..client import Client
    c = Client(url)
    rows = {}
    for region in ("prostate", "domain"):
        for r in c.leaderboard(suite, region=region, metric="eps_abs")["rows"]:
            if r["kind"] == "method" and r.get("mean_runtime_s"):
                rows.setdefault(r["method"], {"method": r["method"], "runtime_s": r["mean_runtime_s"]})[region] = r["mean"]
    return list(rows.values())


def plot(records: list[dict], board: list[dict], path: Path, title: str) -> None:
    """Plot ε_abs (mm) against runtime (s) in the prostate and the domain, with the Pareto front and the board, into
    ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sign = _sign("eps_abs")
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    ok = [r for r in records if r["status"] == "ok" and r["scores"] and r["method"] != "identity"]
    methods = sorted({r["method"] for r in ok})
    colors = dict(zip(methods, plt.cm.tab10.colors))
    for ax, region in zip(axes, ("prostate", "domain")):
        pts = [(max(r["runtime_s"], 1e-3), sign * r["scores"][region]["eps_abs_mean"]) for r in ok]
        for m in methods:
            xs = [p[0] for p, r in zip(pts, ok) if r["method"] == m]
            ys = [sign * p[1] for p, r in zip(pts, ok) if r["method"] == m]
            ax.scatter(xs, ys, s=22, color=colors[m], label=m, alpha=0.8)
        front = pareto(pts)
        ax.step([pts[i][0] for i in front], [sign * pts[i][1] for i in front], where="post", color="k", lw=1.2,
                label="Pareto front")
        ax.scatter([pts[i][0] for i in front], [sign * pts[i][1] for i in front], s=70, facecolors="none",
                   edgecolors="k")
        ident = [r for r in records if r["method"] == "identity" and r["status"] == "ok"]
        if ident:
            ax.axhline(ident[0]["scores"][region]["eps_abs_mean"], color="grey", ls="--", lw=1, label="identity")
        for b in board:
            if b.get(region) is not None:
                ax.scatter([b["runtime_s"]], [b[region]], marker="*", s=160, color="gold", edgecolors="k", zorder=5)
                ax.annotate(b["method"], (b["runtime_s"], b[region]), fontsize=7, xytext=(4, 4),
                            textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("runtime (s, log)")
        ax.set_ylabel(f"ε_abs mean in {region} (mm, log)")
        ax.set_title(f"{region}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(title + ("  (stars: leaderboard, declared runtimes)" if board else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    """Run the speed-accuracy sweep of the reference methods and write its JSON and figure; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="pelvis-quick")
    ap.add_argument("--case", action="append", default=None, help="case id(s); default <suite>-c00-exp1")
    ap.add_argument("--data-dir", default=os.environ.get("PHYSREG_DATA_DIR", "./data"))
    ap.add_argument("--quick", action="store_true", help="a smaller grid")
    ap.add_argument("--url", default=None, help="service URL: add its leaderboard's declared runtimes")
    ap.add_argument("--ci-report", default=None, help="or: the leaderboard rows of a ci_reference JSON report "
                    "(mean declared runtime and suite-mean ε_abs per method, as the CI's board showed them)")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--out", default="results")
    ap.add_argument("--replot", default=None, help="no new trials: the trials of this speed_accuracy.json, "
                    "with the board of --url / --ci-report")
    args = ap.parse_args(argv)
    if args.replot:
        import json
        old = json.loads(Path(args.replot).read_text())
        cases, records, args.suite = old["cases"], old["trials"], old.get("suite", args.suite)
    else:
        cases, records = args.case or [case_id(args.suite, 0, "exp1")], []
        bundles = ensure_cases(args.data_dir, args.suite, cases)
    for cid in ([] if args.replot else cases):
        for method, params in grid(args.quick):
            rec = trial(bundles[cid], method, params, timeout_s=args.timeout)
            records.append(rec)
            sc = rec.get("scores") or {}
            print(f"{cid} {method} {params}: {rec['status']} {rec.get('reason', '')}"
                  + (f" {rec['runtime_s']:.2f} s prostate {sc['prostate']['eps_abs_mean']:.3f} domain "
                     f"{sc['domain']['eps_abs_mean']:.3f}" if sc else ""), flush=True)
    board = leaderboard_points(args.url, args.suite) if args.url else []
    if args.ci_report:
        import json
        rep = json.loads(Path(args.ci_report).read_text())["methods"]
        board += [{"method": f"board: {m}", "runtime_s": r["mean_runtime_s"], **r["mean"]} for m, r in rep.items()
                  if r.get("mean_runtime_s")]
    out = Path(args.out)
    fronts = {}
    for region in ("prostate", "domain"):
        ok = [r for r in records if r["status"] == "ok" and r["scores"] and r["method"] != "identity"]
        pts = [(r["runtime_s"], _sign("eps_abs") * r["scores"][region]["eps_abs_mean"]) for r in ok]
        fronts[region] = [{"method": ok[i]["method"], "params": ok[i]["params"], "runtime_s": ok[i]["runtime_s"],
                           "eps_abs_mean": ok[i]["scores"][region]["eps_abs_mean"]} for i in pareto(pts)]
    write_json(out / "speed_accuracy.json", {"suite": args.suite, "cases": cases, "trials": records,
                                             "pareto": fronts, "leaderboard": board})
    plot(records, board, out / "speed_accuracy.png", f"speed against accuracy, {', '.join(cases)}")
    for region, front in fronts.items():
        print(f"Pareto front ({region}):")
        for f in front:
            print(f"  {f['runtime_s']:8.2f} s  {f['eps_abs_mean']:.3f} mm  {f['method']} {f['params']}")
    failed = [r for r in records if r["status"] != "ok"]
    for r in failed:
        print(f"failed: {r['method']} {r['params']}: {r['reason']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
