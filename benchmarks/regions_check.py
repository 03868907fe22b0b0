"""Does a real registration beat the zero field where registration is hard? (issue: regions)

For every public case of a built suite (bundles under ``CASES/<suite>/``), SimpleITK's Demons
(100 iterations; fixed = deformed image, moving = reference image, so its displacement field is
the inverse-convention field on the deformed grid) and the zero field are scored with
``solver.scoring.score_field``, and their ε_abs means compared per region, in particular
``periprostatic`` and ``moving``. Also the Pearson correlation of every pair of truth fields
(``solver.suites.field_correlation``). Results go to a JSON file.

    python -m benchmarks.regions_check --cases ./data/cases --suite pelvis-quick --out regions_check.json

This reads bundles directly (it is an audit of the cases, not a participant run over HTTP).
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

REGIONS = ("domain", "prostate", "periprostatic", "moving")
KEY_REGIONS = ("periprostatic", "moving")


@dataclass
class CaseResult:
    case_id: str
    prostate_mean_u_mm: float | None
    moving_fraction: float           # of the domain's voxels
    eps_zero: dict = field(default_factory=dict)      # region -> mean ε_abs (mm) of the zero field
    eps_demons: dict = field(default_factory=dict)    # region -> mean ε_abs (mm) of Demons
    demons_s: float = 0.0
    demons_beats_zero: dict = field(default_factory=dict)


def demons_inverse_field(reference: np.ndarray, deformed: np.ndarray, grid, iterations: int = 100,
                         sigma_mm: float | None = None) -> np.ndarray:
    """SimpleITK DemonsRegistrationFilter, fixed = deformed, moving = reference: (Z,Y,X,3) mm, LPS."""
    import SimpleITK as sitk

    fixed = grid.to_sitk(deformed.astype(np.float32))
    moving = grid.to_sitk(reference.astype(np.float32))
    f = sitk.DemonsRegistrationFilter()
    f.SetNumberOfIterations(iterations)
    f.SetSmoothDisplacementField(True)
    f.SetStandardDeviations(float(sigma_mm if sigma_mm is not None else max(grid.spacing)))
    disp = f.Execute(fixed, moving)
    return sitk.GetArrayFromImage(disp).astype(np.float64)


def check_case(path: Path, iterations: int = 100, sigma_mm: float | None = None) -> CaseResult:
    """Score the zero field and Demons on one bundle: mean ε_abs (mm) per region."""
    from solver.bundle import BundleReader
    from solver.scoring import CaseTruth, score_field

    with BundleReader(path) as b:
        truth = CaseTruth.from_bundle(b)
        ref, dfm, stats = b.array("reference/image"), b.array("deformed/image"), b.stats
    zero = score_field(truth, np.zeros(truth.grid.shape + (3,)), "inverse")
    t = time.perf_counter()
    w = demons_inverse_field(ref, dfm, truth.grid, iterations, sigma_mm)
    dt = time.perf_counter() - t
    dem = score_field(truth, w, "inverse")
    regions = [r for r in REGIONS if r in zero]
    res = CaseResult(case_id=path.stem, prostate_mean_u_mm=stats.get("prostate_mean_displacement_mm"),
                     moving_fraction=float(zero.get("moving", {}).get("n_voxels", {}).get("mean", 0.0)
                                           / zero["domain"]["n_voxels"]["mean"]),
                     eps_zero={r: zero[r]["eps_abs"]["mean"] for r in regions},
                     eps_demons={r: dem[r]["eps_abs"]["mean"] for r in regions}, demons_s=dt)
    res.demons_beats_zero = {r: bool(res.eps_demons[r] < res.eps_zero[r]) for r in regions}
    return res


def correlations(paths: list[Path]) -> dict:
    """Pearson correlation of every pair of truth fields; the largest and its pair."""
    from solver.bundle import BundleReader
    from solver.suites import field_correlation

    fields = {}
    for p in paths:
        with BundleReader(p) as b:
            fields[p.stem] = (b.array("truth/forward"), b.array("truth/valid").astype(bool))
    pairs = {f"{i} | {j}": field_correlation(*fields[i], *fields[j]) for i, j in itertools.combinations(sorted(fields), 2)}
    worst = max(pairs, key=pairs.get) if pairs else None
    return {"max": pairs.get(worst), "max_pair": worst, "n_pairs": len(pairs), "pairs": pairs}


def main(argv: list[str] | None = None) -> dict:
    """Check the regions of a suite's cases and write the results file; returns the results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", required=True, help="the cases folder (DATA_DIR/cases)")
    ap.add_argument("--suite", default="pelvis-quick")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--sigma-mm", type=float, default=None,
                    help="Gaussian smoothing of the Demons field, mm (default: one voxel)")
    ap.add_argument("--out", default="regions_check.json")
    args = ap.parse_args(argv)
    paths = sorted((Path(args.cases) / args.suite).glob("*.h5"))
    if not paths:
        raise SystemExit(f"no bundles under {Path(args.cases) / args.suite}")
    results = []
    for p in paths:
        r = check_case(p, args.iterations, args.sigma_mm)
        results.append(r)
        print(f"{r.case_id}: prostate |u| {r.prostate_mean_u_mm:.2f} mm, moving {100 * r.moving_fraction:.1f}% | "
              + "  ".join(f"{k} zero {r.eps_zero.get(k, float('nan')):.3f} demons {r.eps_demons.get(k, float('nan')):.3f}"
                          for k in KEY_REGIONS), flush=True)
    ok = all(r.demons_beats_zero.get(k, False) for r in results for k in KEY_REGIONS)
    rank = {reg: {"zero_ranks_first": sum(r.eps_zero[reg] <= r.eps_demons[reg] for r in results if reg in r.eps_zero),
                  "n_cases": sum(reg in r.eps_zero for r in results)} for reg in REGIONS}
    out = {"suite": args.suite, "iterations": args.iterations, "sigma_mm": args.sigma_mm, "demons_beats_zero_everywhere": ok,
           "identity_rank": rank, "cases": [asdict(r) for r in results], "correlation": correlations(paths)}
    Path(args.out).write_text(json.dumps(out, indent=2, sort_keys=True))
    c = out["correlation"]
    print(f"demons beats zero in {', '.join(KEY_REGIONS)} on every case: {ok}; max field correlation "
          f"{c['max']:.3f} ({c['max_pair']}); -> {args.out}")
    return out


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(0 if main()["demons_beats_zero_everywhere"] else 1)
