"""Stability where methods fail: error against load magnitude and against added image noise, per method.

    python -m benchmarks.experiments.stability [--suite pelvis-quick] [--scales 0.25 0.5 1 2 4 6 8 9 10 12 16]
        [--noise 0 10 25 50 100 200] [--repeats 3] [--noise-model ct|white] [--fem-only]

Two load series. The *controlled* ladder, on which each method's limit is read, is one load pattern
(the suite's ×4 draw of anatomy 0) at every scale of ``--scales`` × nominal, so that only the
magnitude changes from rung to rung; its cases (all but ×4, which is the suite's own) are built into
``<out>/cases/<suite>-stability`` (never into the served data dir), and a scale above ×4 whose FEM
build fails ends the ladder there (reported). The *suite* series is the suite's own rungs ×0.5, exp1,
×2 and ×4: each draws its own pattern (issue 7), so it shows the spread across patterns, not a limit.
The FEM side of the controlled ladder is recorded per rung (``ladder_physics``: model, prostate mean
|u|, min det F, the prostate's truth uncertainty) with where the model stops being honest: the first
scale whose build fails (Newton does not reach the load, or the data fold elements), or that
compresses an element with no prescribed node below det F = ``HONEST_DET_F`` (tissue crushed
five-fold: there the constitutive law, not the tissue, decides the answer; elements on the
prescribed walls are set by the data). ``--fem-only`` builds and records that ladder, no method.

The noise ladder adds noise of each σ (HU) to the deformed image of exp1, ``--repeats`` independent
realisations per σ, with the case's own CT noise model by default (ramp-filtered noise power
spectrum, as the phantom's acquisition noise) or white noise. A σ fails when most of its
realisations fail; the row reports the median and the range over them.

Failure (issue 8): prostate ε_abs > 50 % of the prostate's mean |u|, or folding > 1 % of the domain's
voxels, or a non-finite field; a method that raises or times out fails with its reason. Reported per
method: the smallest magnitude, above one it passes, at which it fails.
"""
from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

from .common import FAIL_FOLD, FAIL_REL, NOISE_MODELS, case_id, ensure_cases, failure, trial, write_json

METHODS = ("demons", "diffeomorphic-demons", "level-set", "viscous-fluid", "fluid-like-demons")
SCALES = (0.25, 0.5, 1.0, 2.0, 4.0, 6.0, 8.0, 9.0, 10.0, 12.0, 16.0)  # up to where the FEM stops: a failed build ends it
SUITE_RUNGS = ((0.5, "ladder-x0.5"), (1.0, "exp1"), (2.0, "ladder-x2"), (4.0, "ladder-x4"))
PATTERN_TAG = "ladder-x4"  # the drawn load pattern the controlled ladder scales
HONEST_DET_F = 0.2  # below it an element is compressed five-fold: the constitutive law decides the answer


def suite_rungs(suite: str, data_dir: str) -> list[tuple[float, Path]]:
    """[(scale, bundle)] of the suite's own ladder of anatomy 0 (each rung its own drawn pattern)."""
    ids = {s: case_id(suite, 0, tag) for s, tag in SUITE_RUNGS}
    bundles = ensure_cases(data_dir, suite, list(ids.values()))
    return [(s, bundles[cid]) for s, cid in ids.items()]


def controlled_ladder(suite: str, data_dir: str, out: Path, scales) -> tuple[list, list]:
    """[(scale, bundle)] of one load pattern (the suite's ×4 draw) at every scale, and [(scale, reason)]
    of the builds that failed (above ×4 the first failure ends the ladder)."""
    from solver.bundle import BundleReader
    from solver.pipeline import build_case, bundle_path
    from solver.scene import Scene
    top_id = case_id(suite, 0, PATTERN_TAG)
    top_path = ensure_cases(data_dir, suite, [top_id])[top_id]
    with BundleReader(top_path) as b:  # the draw the bundle holds (a build may have drawn its load again)
        top = Scene.model_validate(b.scene)
    rungs, invalid = [], []
    for s in sorted(scales):
        if s == 4.0:
            rungs.append((s, top_path))
            continue
        sc = top.model_copy(update={"case_id": case_id(suite, 0, f"pattern-x{s:g}"), "suite": f"{suite}-stability",
                                    "name": f"{top.name} x{s:g}",
                                    "load": top.load.model_copy(update={"scale": top.load.scale * s / 4.0}),
                                    "tags": {**top.tags, "ladder_scale": s}})
        path = bundle_path(out / "cases", sc)
        try:
            if not path.exists():
                build_case(sc, out / "cases", progress=False)
            rungs.append((s, path))
        except Exception as exc:  # the FEM is no longer valid here
            invalid.append((s, f"{type(exc).__name__}: {exc}"))
            if s > 4.0:
                break
    return rungs, invalid


def crushed_elements(nodes, tets, u, prescribed) -> dict:
    """Elements compressed below ``HONEST_DET_F`` (det F per P1 tet): all of them, and those with no
    prescribed node (``free``: tissue the law, not the data, crushed)."""
    import numpy as np

    from solver.meshcheck import min_jacobian
    J = min_jacobian(nodes, tets, u)
    on = np.zeros(len(nodes), bool)
    on[np.asarray(prescribed, dtype=np.int64)] = True
    low = J < HONEST_DET_F
    return {"elements": int(len(tets)), "crushed": int(low.sum()),
            "crushed_free": int((low & ~on[np.asarray(tets)].any(axis=1)).sum()), "min_det_F": float(J.min())}


def ladder_physics(rungs: list[tuple[float, Path]], invalid: list[tuple[float, str]]) -> dict:
    """:func:`ladder_summary` of the controlled ladder's bundles (their stats and shipped meshes)."""
    from solver.bundle import BundleReader
    got = []
    for s, path in rungs:
        with BundleReader(path) as b:
            a = b.array
            got.append((s, path.stem, b.stats,
                        crushed_elements(a("mesh/nodes"), a("mesh/tets"), a("mesh/displacement"), a("mesh/constrained"))))
    return ladder_summary(got, invalid)


def ladder_summary(rungs: list[tuple[float, str, dict, dict]], invalid: list[tuple[float, str]]) -> dict:
    """Per rung (scale, case id, bundle stats, :func:`crushed_elements`): model, prostate mean |u|, min det F,
    crushed elements and the prostate's truth uncertainty. The model is honest at a rung that was built
    (``invalid``: the scales whose build failed, with the reason) and crushed no free element; the
    ladder ends at the first rung that is not (``ends_at``), and ``honest_up_to`` is the rung below it."""
    rows = sorted(({"scale": s, "case": cid, "model": st.get("model"),
                    "prostate_mean_u_mm": st.get("prostate_mean_displacement_mm"),
                    "prostate_max_u_mm": st.get("prostate_max_displacement_mm"),
                    "min_det_F": st.get("min_det_jacobian"), **{k: v for k, v in cr.items() if k != "min_det_F"},
                    "prostate_truth_uncertainty_mm": (st.get("truth_uncertainty_mm") or {}).get("prostate")}
                   for s, cid, st, cr in rungs), key=lambda r: r["scale"])
    ends = [(r["scale"], f"{r['crushed_free']} element(s) away from the prescribed surfaces compressed "
                         f"below det F = {HONEST_DET_F:g} ({r['crushed']} in all)")
            for r in rows if r["crushed_free"] > 0] + list(invalid)
    end = min(ends) if ends else None
    honest = [r for r in rows if end is None or r["scale"] < end[0]]
    motion = [r["prostate_mean_u_mm"] for r in rows if r["prostate_mean_u_mm"] is not None]
    return {"rungs": rows, "det_F_limit": HONEST_DET_F,
            "build_fails_at": ({"scale": min(invalid)[0], "reason": min(invalid)[1]} if invalid else None),
            "ends_at": {"scale": end[0], "reason": end[1]} if end else None,
            "honest_up_to": ({"scale": honest[-1]["scale"], "prostate_mean_u_mm": honest[-1]["prostate_mean_u_mm"]}
                             if honest else None),
            "prostate_mean_u_range_mm": [min(motion), max(motion)] if motion else None}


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
    series = ((axes[0], "load", "o-", ""), (axes[0], "suite_load", "s:", " (suite rungs)"), (axes[1], "noise", "o-", ""))
    for ax, kind, style, suffix in series:
        for i, m in enumerate(METHODS):
            rows = sorted(results.get(kind, {}).get(m, []), key=lambda r: r["magnitude"])
            pts = [r for r in rows if r.get("rel") is not None]
            if not rows:
                continue
            color = plt.cm.tab10.colors[i]
            ax.plot([r["magnitude"] for r in pts], [r["rel"] for r in pts], style, label=m + suffix, color=color,
                    alpha=0.45 if suffix else 1.0)
            spread = [r for r in pts if r.get("rel_range")]
            if spread:
                ax.vlines([r["magnitude"] for r in spread], [r["rel_range"][0] for r in spread],
                          [r["rel_range"][1] for r in spread], color=color, lw=1)
            for r in rows:
                if r["failure"] and not suffix:
                    ax.scatter([r["magnitude"]], [r["rel"] if r.get("rel") is not None else FAIL_REL * 2],
                               marker="x", s=90, color=color, zorder=5)
    for ax, xlabel in ((axes[0], "load scale (× nominal; solid: one pattern, dotted: suite rungs)"),
                       (axes[1], "added noise σ (HU; median and range of the realisations)")):
        ax.axhline(FAIL_REL, color="r", ls="--", lw=1, label=f"failure: ε_abs > {FAIL_REL:.0%} of mean |u|")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("prostate ε_abs / mean |u| (x: failed)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_xscale("log", base=2)
    axes[0].legend(fontsize=6, ncol=2)
    fig.suptitle(f"stability (failure also: folding > {100 * FAIL_FOLD:.0f}%, non-finite, raised, timed out)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _row(rec: dict, magnitude: float) -> dict:
    p = (rec.get("scores") or {}).get("prostate")
    return {"magnitude": magnitude, "status": rec["status"], "failure": failure(rec), "runtime_s": rec.get("runtime_s"),
            "eps_abs": p["eps_abs_mean"] if p else None, "truth_disp": p["truth_disp_mean"] if p else None,
            "rel": p["eps_abs_mean"] / p["truth_disp_mean"] if p and p["truth_disp_mean"] else None,
            "fold": ((rec.get("scores") or {}).get("domain") or {}).get("fold_fraction"),
            "case": rec.get("case"), "reason": rec.get("reason")}


def pooled(rows: list[dict], magnitude: float) -> dict:
    """One row from the realisations of one noise level: median ε_abs and ratio, their range, and a
    failure when most realisations failed (``k of n failed: <the first reason>``)."""
    failed = [r for r in rows if r["failure"]]
    rel = [r["rel"] for r in rows if r.get("rel") is not None]
    eps = [r["eps_abs"] for r in rows if r.get("eps_abs") is not None]
    return {"magnitude": magnitude, "repeats": len(rows), "failed_repeats": len(failed),
            "failure": f"{len(failed)} of {len(rows)} realisations failed: {failed[0]['failure']}"
            if 2 * len(failed) > len(rows) else None,
            "rel": statistics.median(rel) if rel else None, "rel_range": [min(rel), max(rel)] if rel else None,
            "eps_abs": statistics.median(eps) if eps else None, "eps_abs_range": [min(eps), max(eps)] if eps else None,
            "truth_disp": next((r["truth_disp"] for r in rows if r.get("truth_disp") is not None), None),
            "runtime_s": statistics.median([r["runtime_s"] for r in rows if r.get("runtime_s") is not None] or [0.0]),
            "realisations": rows}


def _cell(lim: dict, rows: list[dict]) -> str:
    top = max(r["magnitude"] for r in rows)
    return (f"{lim['breaks_at']:g} ({lim['reason']})" if lim.get("breaks_at") is not None
            else "fails at every rung" if lim.get("first_pass") is None else f"not up to {top:g}")


def finish(report: dict, out: Path) -> None:
    """Limits per method, JSON, PNG and Markdown from the raw results."""
    results = report["results"]
    report["limits"] = {kind: {m: limits(rows) for m, rows in results[kind].items()} for kind in results}
    write_json(out / "stability.json", report)
    plot(results, out / "stability.png")
    lines = ["| method | load (one pattern): breaks at | failing scales | suite rungs failing "
             "| noise σ (HU): breaks at | failing σ |", "|---|---|---|---|---|---|"]
    for m in results["load"]:
        lim = report["limits"]
        cells = [_cell(lim["load"][m], results["load"][m]),
                 ", ".join(f"{x:g}" for x in lim["load"][m]["failing"]) or "none",
                 ", ".join(f"{x:g}" for x in lim.get("suite_load", {}).get(m, {}).get("failing", [])) or "none"]
        if m in results.get("noise", {}):
            cells += [_cell(lim["noise"][m], results["noise"][m]),
                      ", ".join(f"{x:g}" for x in lim["noise"][m]["failing"]) or "none"]
        else:
            cells += ["not run", ""]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines.append(f"\nOne pattern: {report.get('pattern')}; noise: {report.get('noise_model')} model, "
                 f"{report.get('repeats')} realisations per σ.")
    if report.get("fem_invalid"):
        lines.append(f"\nFEM build failed: {report['fem_invalid']}")
    (out / "stability.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv=None) -> int:
    """Run the load-ladder and noise stability experiment and write its results under ``--out``; returns the exit code."""
    from ..ci_reference import CI_METHODS
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="pelvis-quick")
    ap.add_argument("--data-dir", default=os.environ.get("PHYSREG_DATA_DIR", "./data"))
    ap.add_argument("--scales", type=float, nargs="*", default=list(SCALES),
                    help="load scales (× nominal) of the one-pattern ladder")
    ap.add_argument("--noise", type=float, nargs="*", default=[0.0, 10.0, 25.0, 50.0, 100.0, 200.0],
                    help="noise σ (HU) added to the deformed image of exp1")
    ap.add_argument("--repeats", type=int, default=3, help="noise realisations per σ")
    ap.add_argument("--noise-model", choices=NOISE_MODELS, default="ct",
                    help="ct: the case's own acquisition-noise model (ramp NPS); white: per-voxel")
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--out", default="results")
    ap.add_argument("--replot", default=None, help="only recompute limits, chart and table from this stability.json")
    ap.add_argument("--fem-only", action="store_true",
                    help="build the one-pattern ladder and record its physics (ladder_physics.json); run no method")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    out = Path(args.out)
    if args.replot:
        import json
        finish(json.loads(Path(args.replot).read_text()), out)
        return 0
    rungs, invalid = controlled_ladder(args.suite, args.data_dir, out, args.scales)
    physics = {"suite": args.suite, "pattern": f"{case_id(args.suite, 0, PATTERN_TAG)} scaled",
               **ladder_physics(rungs, invalid)}
    write_json(out / "ladder_physics.json", physics)
    for r in physics["rungs"]:
        print(f"x{r['scale']:g}: {r['model']}, prostate mean |u| {r['prostate_mean_u_mm']} mm, "
              f"min det F {r['min_det_F']}, crushed {r['crushed']} ({r['crushed_free']} free)", flush=True)
    print(f"ends at: {physics['ends_at']}; honest up to: {physics['honest_up_to']}", flush=True)
    if args.fem_only:
        return 0
    suite = suite_rungs(args.suite, args.data_dir)
    exp1 = dict(suite)[1.0]
    results = {"load": {}, "suite_load": {}, "noise": {}}
    for m in args.methods:
        params = CI_METHODS.get(m, {})
        for kind, ladder in (("load", rungs), ("suite_load", suite)):
            for s, bundle in ladder:
                results[kind].setdefault(m, []).append(_row(trial(bundle, m, params, timeout_s=args.timeout), s))
                print(f"{kind} x{s:g} {m}: {results[kind][m][-1]}", flush=True)
        for sd in args.noise:
            reps = 1 if sd == 0 else args.repeats  # no noise added: one run is all there is
            rows = [_row(trial(exp1, m, params, timeout_s=args.timeout, noise_sd=sd, seed=1000 * int(sd) + k,
                               noise_model=args.noise_model), sd) for k in range(reps)]
            results["noise"].setdefault(m, []).append(pooled(rows, sd))
            print(f"noise {sd:g} {m}: {({k: v for k, v in results['noise'][m][-1].items() if k != 'realisations'})}",
                  flush=True)
    report = {"suite": args.suite, "failure_definition": {
        "prostate_rel": FAIL_REL, "fold_fraction": FAIL_FOLD, "non_finite": True, "raised_or_timeout": True},
        "pattern": physics["pattern"], "noise_model": args.noise_model,
        "repeats": args.repeats, "fem_invalid": invalid, "ladder_physics": physics, "results": results,
        "ladder": [s for s, _ in rungs], "suite_ladder": [s for s, _ in suite]}
    finish(report, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
