"""Report of benchmarks/solver_scaling.py: a line per level, the chart and the summary figures."""
from __future__ import annotations

import numpy as np

PIPELINE = ["mesh", "assembly", "amg_cg", "truth_fields", "warp_sitk"]  # the stages a case build runs


def print_row(r: dict) -> None:
    """One line per level: the stage times, iterations and peak RSS."""
    if "error" in r:
        print(f"{r['target_dof']:.0e}: ERROR {r['error']}")
        return
    t = r["times"]
    parts = [f"{r['dof']:>8d} DOF", f"asm {t['assembly']:.2f}s"]
    if "assembly_skfem" in t:
        parts.append(f"skfem {t['assembly_skfem']:.2f}s (x{t['assembly_skfem'] / t['assembly']:.1f})")
    parts.append(f"AMG setup {t['amg_setup']:.2f}s solve {t['amg_solve']:.2f}s it {r['amg']['iterations']}")
    if "jacobi" in r:
        parts.append(f"Jacobi {t.get('jacobi_cg', float('nan')):.2f}s it {r['jacobi']['iterations']}")
    if "direct" in t:
        parts.append(f"spsolve {t['direct']:.2f}s (x{t['direct'] / t['amg_cg']:.1f} vs AMG-CG)")
    parts.append(f"truth {t['truth_fields']:.2f}s warp {t['warp_sitk']:.2f}s")
    parts.append(f"pipeline {r['pipeline_s']:.1f}s peak {r['pipeline_peak_rss_gb']:.2f} GB")
    print(" | ".join(parts), flush=True)


def plot(rows: list[dict], path: str) -> None:
    """PNG of wall time per stage against DOF (log-log), and peak RSS and AMG-CG iterations."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if "error" not in r]
    dof = np.array([r["dof"] for r in rows])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for key, lbl in (("assembly", "assembly (ours)"), ("assembly_skfem", "assembly (scikit-fem)"),
                     ("amg_setup", "AMG setup"), ("amg_solve", "AMG-CG solve"), ("jacobi_cg", "Jacobi-CG"),
                     ("direct", "spsolve"), ("truth_fields", "truth fields"), ("warp_sitk", "warp (SimpleITK)")):
        pts = [(r["dof"], r["times"][key]) for r in rows if key in r["times"]]
        if pts:
            x, y = zip(*pts)
            a1.loglog(x, y, "o-", label=lbl)
    a1.loglog(dof, [r["pipeline_s"] for r in rows], "k-", lw=2, label="pipeline")
    a1.set_xlabel("DOF")
    a1.set_ylabel("wall time (s)")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=7, loc="upper left", ncol=2, framealpha=0.8)
    a2.semilogx(dof, [r["pipeline_peak_rss_gb"] for r in rows], "o-", label="peak RSS (GB)")
    a2.set_xlabel("DOF")
    a2.set_ylabel("peak RSS (GB)")
    ax = a2.twinx()
    ax.semilogx(dof, [r["amg"]["iterations"] for r in rows], "s--", color="C3", label="AMG-CG iterations")
    ax.set_ylabel("AMG-CG iterations")
    a2.grid(True, which="both", alpha=0.3)
    fig.suptitle("P1 elasticity on a two-material box, 2 cores")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summary(rows: list[dict]) -> dict:
    """Iteration growth, assembly and solver speed-ups and the largest level's figures, from the rows."""
    ok = [r for r in rows if "error" not in r]
    s: dict = {}
    if ok:
        s["iterations_growth"] = ok[-1]["amg"]["iterations"] / max(ok[0]["amg"]["iterations"], 1)
        s["iterations"] = {str(r["dof"]): r["amg"]["iterations"] for r in ok}
        s["assembly_speedup_vs_skfem"] = {str(r["dof"]): r["times"]["assembly_skfem"] / r["times"]["assembly"]
                                          for r in ok if "assembly_skfem" in r["times"]}
        s["assembly_speedup_vs_skfem_best_of_3"] = {
            str(r["dof"]): r["assembly_best_of_3"]["assembly_skfem"] / r["assembly_best_of_3"]["assembly"]
            for r in ok if "assembly_skfem" in r.get("assembly_best_of_3", {})}
        s["amg_cg_speedup_vs_direct"] = {str(r["dof"]): r["times"]["direct"] / r["times"]["amg_cg"]
                                         for r in ok if "direct" in r["times"]}
        s["amg_cg_speedup_vs_jacobi"] = {str(r["dof"]): r["times"]["jacobi_cg"] / r["times"]["amg_cg"]
                                         for r in ok if "jacobi_cg" in r["times"]}
        big = ok[-1]
        s["largest"] = {"dof": big["dof"], "pipeline_s": big["pipeline_s"],
                        "pipeline_peak_rss_gb": big["pipeline_peak_rss_gb"],
                        "truth_fields_s": big["times"]["truth_fields"], "n_voxels": big["n_voxels"]}
    return s
