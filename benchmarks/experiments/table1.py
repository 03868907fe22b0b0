"""The paper's Table 1 (Lee, Lin & Foskey 2008): exp1 (surface-driven) and exp2 (bladder pressure)
on anatomy 0, Demons, level-set and fluid flow; ε_abs (cm) and ε_rel, mean(std), whole domain and
prostate; the paper's numbers beside ours, and which of its findings we reproduce.

    python -m benchmarks.experiments.table1 [--suite pelvis-v1|pelvis-quick] [--data-dir DATA] [--out results]

Cases missing from ``<DATA>/cases`` are built (only the two needed).
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from .common import case_id, ensure_cases, trial, write_json

METHODS = {"demons": "Demons", "level-set": "Level-Set", "viscous-fluid": "Fluid Flow"}
# Table 1 of the paper: (mean, std); ε_abs in cm.
PAPER = {
    "exp1": {"demons": {"domain_abs": (0.26, 0.41), "domain_rel": (0.41, 1.55), "prostate_abs": (0.16, 0.18),
                        "prostate_rel": (0.16, 0.13)},
             "level-set": {"domain_abs": (1.10, 0.91), "domain_rel": (2.50, 15.58), "prostate_abs": (1.12, 0.57),
                           "prostate_rel": (1.28, 0.61)},
             "viscous-fluid": {"domain_abs": (0.37, 0.37), "domain_rel": (0.82, 3.93), "prostate_abs": (0.30, 0.19),
                               "prostate_rel": (0.32, 0.12)}},
    "exp2": {"demons": {"domain_abs": (0.05, 0.03), "domain_rel": (0.75, 5.21), "prostate_abs": (0.04, 0.03),
                        "prostate_rel": (0.57, 0.57)},
             "level-set": {"domain_abs": (0.72, 1.00), "domain_rel": (11.77, 127.16), "prostate_abs": (0.35, 0.36),
                           "prostate_rel": (4.62, 5.97)},
             "viscous-fluid": {"domain_abs": (0.17, 0.16), "domain_rel": (2.10, 10.33), "prostate_abs": (0.04, 0.03),
                               "prostate_rel": (0.50, 0.41)}},
}
ROWS = [("domain_abs", "ϵ_abs (cm)"), ("domain_rel", "ϵ_rel"), ("prostate_abs", "ϵ_abs (cm) in prostate"),
        ("prostate_rel", "ϵ_rel in prostate")]


def ours(rec: dict) -> dict:
    """The four Table 1 cells of a trial: (mean, std), ε_abs in cm."""
    if rec["status"] != "ok" or not rec["scores"]:
        return {}
    out = {}
    for region in ("domain", "prostate"):
        s = rec["scores"][region]
        out[f"{region}_abs"] = (s["eps_abs_mean"] / 10.0, s["eps_abs_std"] / 10.0)
        out[f"{region}_rel"] = (s["eps_rel_mean"], s["eps_rel_std"])
    return out


def _cell(v) -> str:
    return "—" if v is None else f"{v[0]:.2f}({v[1]:.2f})" if v[0] < 100 else f"{v[0]:.1f}({v[1]:.1f})"


def markdown(table: dict, meta: dict) -> str:
    """Table 1 (ours beside the paper's) as Markdown."""
    head = "| | " + " | ".join(f"{e} {METHODS[m]}" for e in ("Exp 1", "Exp 2") for m in METHODS) + " |"
    sep = "|---" * 7 + "|"
    lines = [f"# Table 1 on {meta['suite']} anatomy 0 (ours) beside the paper\n", head, sep]
    for key, label in ROWS:
        lines.append(f"| {label} (ours) | " + " | ".join(_cell(table[e][m].get(key)) for e in ("exp1", "exp2")
                                                       for m in METHODS) + " |")
        lines.append(f"| {label} (paper) | " + " | ".join(_cell(PAPER[e][m][key]) for e in ("exp1", "exp2")
                                                        for m in METHODS) + " |")
    lines.append("\nTrue motion (ours): " + "; ".join(
        f"{e}: mean |u| domain {meta['truth'][e]['domain']:.2f} mm, prostate {meta['truth'][e]['prostate']:.2f} mm"
        for e in ("exp1", "exp2") if e in meta["truth"]))
    lines.append("\nRuntimes (s): " + "; ".join(f"{e} {m} {meta['runtime'][e][m]:.1f}" for e in meta["runtime"]
                                               for m in meta["runtime"][e] if meta["runtime"][e][m] is not None))
    lines.append("\n## The paper's findings\n")
    lines += [f"- {f['finding']}: **{'reproduced' if f['holds'] else 'not reproduced'}** ({f['detail']})"
              for f in meta["findings"]]
    return "\n".join(lines) + "\n"


def findings(table: dict) -> list[dict]:
    """The paper's qualitative claims, checked on our numbers (None cells make a claim fail)."""
    def val(e, m, k):
        v = table[e][m].get(k)
        return float("inf") if v is None else v[0]
    out = []
    for region in ("domain", "prostate"):
        k = f"{region}_abs"
        e1 = {m: val("exp1", m, k) for m in METHODS}
        out.append({"finding": f"exp1, {region}: Demons has the lowest ε_abs", "holds": min(e1, key=e1.get) == "demons",
                    "detail": ", ".join(f"{m} {10 * v:.2f} mm" for m, v in e1.items())})
        out.append({"finding": f"exp1, {region}: level-set has the highest ε_abs",
                    "holds": max(e1, key=e1.get) == "level-set", "detail": ", ".join(f"{m} {10 * v:.2f} mm"
                                                                                    for m, v in e1.items())})
        smaller = {m: val("exp2", m, k) < val("exp1", m, k) for m in METHODS}
        out.append({"finding": f"{region}: exp2 errors smaller than exp1 (every method)", "holds": all(smaller.values()),
                    "detail": ", ".join(f"{m} {10 * val('exp1', m, k):.2f} -> {10 * val('exp2', m, k):.2f} mm"
                                        for m in METHODS)})
    return out


def main(argv=None) -> int:
    """Reproduce Table 1 (exp1, exp2 of anatomy 0) on a suite and write its JSON and Markdown; returns the exit code."""
    from ..ci_reference import CI_METHODS
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="pelvis-v1", help="pelvis-v1 (the paper's 2 mm) or pelvis-quick (fast)")
    ap.add_argument("--data-dir", default=os.environ.get("PHYSREG_DATA_DIR", "./data"))
    ap.add_argument("--out", default="results")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per-trial timeout, s")
    args = ap.parse_args(argv)
    ids = {e: case_id(args.suite, 0, e) for e in ("exp1", "exp2")}
    bundles = ensure_cases(args.data_dir, args.suite, list(ids.values()))
    table, records = {"exp1": {}, "exp2": {}}, []
    meta = {"suite": args.suite, "truth": {}, "runtime": {"exp1": {}, "exp2": {}}, "params": {}}
    for e, cid in ids.items():
        for m in METHODS:
            rec = trial(bundles[cid], m, CI_METHODS[m], timeout_s=args.timeout)
            records.append(rec)
            table[e][m] = ours(rec)
            meta["runtime"][e][m] = rec.get("runtime_s")
            meta["params"][m] = rec.get("params")
            if rec["status"] == "ok":
                meta["truth"][e] = {r: rec["scores"][r]["truth_disp_mean"] for r in ("domain", "prostate")}
            print(f"{cid} {m}: {rec['status']} {rec.get('reason', '')} {table[e][m]}", flush=True)
    meta["findings"] = findings(table)
    out = Path(args.out)
    write_json(out / f"table1-{args.suite}.json", {"ours": table, "paper": PAPER, "meta": meta, "trials": records})
    md = markdown(table, meta)
    (out / f"table1-{args.suite}.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
