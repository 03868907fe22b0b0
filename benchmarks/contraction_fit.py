"""Fit the discretization estimate's contraction F per region and load type, then check it on other anatomies.

    python -m benchmarks.contraction_fit [--suite pelvis-quick] [--fit-keys calibration-A calibration-B] [--cases exp1 exp2]
                                         [--check N] [--jobs 2] [--out results/contraction_fit.json]

The estimate of a shipped mesh level (solver/levels.py) is its last uniform-refinement difference
times F/(1-F), F the ratio of successive differences d(k, k+1) / d(k-1, k) of the per-region mean
|u_k - u_k+1|. This measures that ratio on levels 2, 1 and 0.5 voxels (8, 4, 2 mm on pelvis-quick)
for exp1 (surface matching: a Dirichlet load) and exp2 (bladder pressure), per region:

- fit: the anatomies and loads of the hidden split's generator keyed by the public strings
  ``--fit-keys`` (no served suite uses them; 3 anatomies per key), F = the geometric mean over them;
- check: the suite's public cases (``physreg verify`` checks c00), held out from the fit: the ratio
  of each one's own d(k, k+1) / d(k-1, k) to the fitted F, which an exact F puts at 1; the estimate
  passes ``physreg verify`` where it lies in [0.5, 2].

It prints the table ``solver.levels.CONTRACTION`` holds (F capped at ``solver.levels.F_MAX``) and
writes every ratio to the JSON file. Each case solves three linear levels (the finest about 770k
DOF on pelvis-quick): about a minute per case and load on one core.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

log = logging.getLogger(__name__)

LEVELS_VOXELS = (2.0, 1.0, 0.5)
TAGS = {"exp1": "dirichlet", "exp2": "pressure"}
RANGE = (0.5, 2.0)


def level_ratios(suite: str, split: str, key: str | None, case_id: str) -> dict:
    """{region: {d01, d12, ratio}} of one case: the mean differences of levels 2/1 and 1/0.5 voxels and their ratio."""
    from solver.anatomy import build_anatomy
    from solver.levels import elastic_mask, field_difference, sample_solution, solve_level
    from solver.loads import day2_targets
    from solver.suites import split_scenes

    t0 = time.perf_counter()
    scene = {s.case_id: s for s in split_scenes(suite, split, key)}[case_id]
    scene = scene.model_copy(update={"mesh": scene.mesh.model_copy(update={"subvoxel_margin_mm": None})})
    anat = build_anatomy(scene)
    targets = day2_targets(scene)
    fields, dofs = [], []
    for h in LEVELS_VOXELS:
        sol = solve_level(scene, anat, h, targets)
        fields.append(sample_solution(sol, anat.grid))
        dofs.append(3 * sol.mesh.n_nodes)
    el = elastic_mask(anat.labels, scene.materials)
    d01 = field_difference(fields[0], fields[1], anat.labels, el, anat.labels_table)
    d12 = field_difference(fields[1], fields[2], anat.labels, el, anat.labels_table)
    regions = {r: {"d01": d01[r]["mean"], "d12": d12[r]["mean"], "ratio": d12[r]["mean"] / d01[r]["mean"]}
               for r, v in d01.items() if isinstance(v, dict) and r in d12 and v["mean"] > 0}
    return {"case_id": case_id, "key": key, "dof": dofs, "time_s": time.perf_counter() - t0, "regions": regions}


def _geo(xs: list[float]) -> float:
    return math.exp(sum(math.log(x) for x in xs) / len(xs))


def fit_and_check(fit: list[dict], check: list[dict], f_max: float) -> dict:
    """Per region: the fitted F (geometric mean of the fit ratios), capped F, and each check case's ratio / F."""
    regions = sorted(set().union(*(c["regions"] for c in fit)))
    out, passed, total = {}, 0, 0
    for r in regions:
        rs = [c["regions"][r]["ratio"] for c in fit if r in c["regions"]]
        F = _geo(rs)
        Fc = min(F, f_max)
        chk = {c["case_id"]: c["regions"][r]["ratio"] / Fc for c in check if r in c["regions"]}
        ok = {k: RANGE[0] <= v <= RANGE[1] for k, v in chk.items()}
        passed += sum(ok.values())
        total += len(ok)
        out[r] = {"fit_ratios": rs, "fit_range": [min(rs), max(rs)], "F_fit": F, "F": round(Fc, 3),
                  "capped": F > f_max, "check_over_F": chk, "check_in_range": ok}
    return {"regions": out, "check_pairs_in_range": passed, "check_pairs": total,
            "default_F": round(max(v["F"] for v in out.values()), 3)}


def main(argv: list[str] | None = None) -> int:
    """Run the fit and the check, print the table, write the JSON report."""
    from solver.levels import F_MAX
    from solver.suites import split_scenes

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="pelvis-quick")
    ap.add_argument("--fit-keys", nargs="+", default=["calibration-A", "calibration-B"])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cases", nargs="+", choices=sorted(TAGS), default=sorted(TAGS),
                    help="the load types to fit (exp1: surface data, exp2: pressure)")
    ap.add_argument("--check", type=int, default=None, metavar="N",
                    help="check on the first N public anatomies only (default: all; physreg verify tests c00)")
    ap.add_argument("--out", default="results/contraction_fit.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    jobs = []  # (role, tag, split, key, case id)
    for tag in args.cases:
        for key in args.fit_keys:
            jobs += [("fit", tag, "test", key, s.case_id) for s in split_scenes(args.suite, "test", key)
                     if s.case_id.endswith("-" + tag)]
        jobs += [("check", tag, "train", None, s.case_id) for s in split_scenes(args.suite, "train")
                 if s.case_id.endswith("-" + tag)][:args.check]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futs = [(j, pool.submit(level_ratios, args.suite, j[2], j[3], j[4])) for j in jobs]
        runs = []
        for j, f in futs:
            res = f.result()
            log.info("%s %s (%s): %.0f s, %s dof", j[0], j[4], j[3] or "public", res["time_s"], res["dof"])
            runs.append((j, res))
    report = {"suite": args.suite, "levels_voxels": list(LEVELS_VOXELS), "fit_keys": args.fit_keys,
              "f_max": F_MAX, "range": list(RANGE), "wall_s": time.perf_counter() - t0, "load_types": {}}
    for tag, kind in TAGS.items():
        if tag not in args.cases:
            continue
        fit = [r for j, r in runs if j[0] == "fit" and j[1] == tag]
        check = [r for j, r in runs if j[0] == "check" and j[1] == tag]
        rep = fit_and_check(fit, check, F_MAX)
        rep.update(case=tag, fit_cases=[r["case_id"] + f" [{r['key']}]" for r in fit],
                   check_cases=[r["case_id"] for r in check], runs=fit + check)
        report["load_types"][kind] = rep
        print(f"{kind}: check pairs in {list(RANGE)}: {rep['check_pairs_in_range']} / {rep['check_pairs']}")
        print("  " + json.dumps({r: v["F"] for r, v in rep["regions"].items()}))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
