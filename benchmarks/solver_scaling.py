"""Solver scaling benchmark: time and peak memory per stage from 1e4 to 1e6 DOF.

    python -m benchmarks.solver_scaling [--max-dof N] [--out results/solver_scaling.json]

Each DOF level runs in a fresh process (so peak RSS is per level) on a structured box mesh
(scikit-fem ``MeshTet.init_tensor``) of a 200 x 160 x 120 mm region with two materials: a
stiff ellipsoidal inclusion (prostate, E = 40 kPa, nu = 0.4) in soft tissue (E = 1 kPa,
nu = 0.35). The box is fixed on its sides and bottom; the top face takes a smooth
prescribed indentation of up to 10 mm (a bladder pressing down). Stages:

mesh, assembly (ours, and scikit-fem's generic assembly up to --skfem-max-dof), condense,
AMG setup + AMG-CG solve, Jacobi-CG (up to --jacobi-max-dof) and scipy ``spsolve`` (up to
--direct-max-dof) on the same system, truth-field fill (forward + exact inverse) on a
2.5M-voxel grid, and the warp of a CT-like image through the inverse field (scipy
``map_coordinates`` and SimpleITK). Peak RSS per stage is sampled by a background thread.

One module (about 320 lines) because it is one command: the stages share the box problem, the
per-level child process and the RSS sampler, and its report helpers already live in
:mod:`benchmarks.scaling_report`.
"""
from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from .scaling_report import PIPELINE, plot, print_row, summary

log = logging.getLogger(__name__)

BOX_MM = (200.0, 160.0, 120.0)
GRID_SIZE = (150, 140, 120)  # 2.52M voxels over the box
DEFAULT_LEVELS = (1e4, 3e4, 1e5, 3e5, 1e6)


@dataclass
class Stages:
    """Wall time of each stage, and its window in wall-clock time for the parent's RSS samples.

    Peak RSS is sampled from the parent process: a sampling thread inside the measured process
    would compete for the GIL and slowed pyamg's setup 2-4x in a trial here.
    """
    times: dict = field(default_factory=dict)
    windows: dict = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str):
        """Time the block as stage ``name``."""
        w0 = time.time()
        t = time.perf_counter()
        yield
        self.times[name] = time.perf_counter() - t
        self.windows[name] = (w0, time.time())


def peaks_from_samples(samples: list[tuple[float, int]], windows: dict) -> dict:
    """Peak RSS (GB) within each stage window; samples are (wall time, rss bytes)."""
    if not samples:
        return {}
    ts = np.array([s[0] for s in samples])
    rss = np.array([s[1] for s in samples], dtype=float)
    out = {}
    for name, (w0, w1) in windows.items():
        i0 = max(int(np.searchsorted(ts, w0)) - 1, 0)
        i1 = min(int(np.searchsorted(ts, w1, side="right")) + 1, len(ts))
        out[name] = float(rss[i0:i1].max() / 1e9)
    return out


def box_problem(target_dof: float):
    """Nodes, tets, per-element (lam, mu), fixed dofs and values for ~target_dof DOF."""
    from skfem import MeshTet

    from solver import fem

    vol = np.prod(BOX_MM)
    h = (vol / (target_dof / 3.0)) ** (1.0 / 3.0)
    n = [max(3, int(round(L / h)) + 1) for L in BOX_MM]
    m = MeshTet.init_tensor(*[np.linspace(0.0, L, k) for L, k in zip(BOX_MM, n)])
    nodes = np.ascontiguousarray(m.p.T)
    tets = fem.orient_tets(nodes, np.ascontiguousarray(m.t.T)).astype(np.int32)
    del m
    cen = nodes[tets].mean(axis=1)
    c = np.array([100.0, 80.0, 50.0])
    inc = (((cen - c) / np.array([22.0, 18.0, 16.0])) ** 2).sum(axis=1) < 1.0
    lam, mu = fem.lame_parameters(np.where(inc, 40.0, 1.0), np.where(inc, 0.4, 0.35))
    eps = 1e-9
    top = nodes[:, 2] > BOX_MM[2] - eps
    wall = ((nodes[:, 0] < eps) | (nodes[:, 0] > BOX_MM[0] - eps) | (nodes[:, 1] < eps)
            | (nodes[:, 1] > BOX_MM[1] - eps) | (nodes[:, 2] < eps))
    fixed_nodes = np.flatnonzero(wall | top)
    vals = np.zeros((len(fixed_nodes), 3))
    x, y = nodes[fixed_nodes, 0], nodes[fixed_nodes, 1]
    bump = np.exp(-(((x - 100.0) / 40.0) ** 2 + ((y - 80.0) / 35.0) ** 2))
    is_top = top[fixed_nodes] & ~wall[fixed_nodes]
    vals[:, 2] = np.where(is_top, -10.0 * bump, 0.0)
    fixed = (3 * fixed_nodes[:, None] + np.arange(3)).ravel()
    return nodes, tets, lam, mu, fixed, vals.ravel(), inc


def run_level(target_dof: float, opts: dict) -> dict:
    """One DOF level, every stage, in the calling process."""
    st = Stages()
    out: dict = {"target_dof": target_dof, "loadavg_start": list(os.getloadavg())}
    with st.stage("mesh"):
        nodes, tets, lam, mu, fixed, vals, inc = box_problem(target_dof)
    out.update(dof=3 * len(nodes), n_tets=int(len(tets)), n_fixed=int(len(fixed)))
    log.info("level %.0e: %d DOF, %d tets", target_dof, out["dof"], len(tets))
    K = _assembly_stages(st, out, nodes, tets, lam, mu, opts)
    u = _solve_stages(st, out, K, fixed, vals, nodes, opts)
    del K
    _field_stages(st, out, nodes, tets, u)
    out["times"] = st.times
    out["windows"] = st.windows
    out["loadavg_end"] = list(os.getloadavg())  # the machine is shared: read wall times with this
    out["cpu_s"] = time.process_time()
    out["pipeline_stages"] = PIPELINE
    out["pipeline_s"] = float(sum(st.times[k] for k in PIPELINE))
    return out


def _assembly_stages(st: Stages, out: dict, nodes, tets, lam, mu, opts: dict):
    """Our assembly, scikit-fem's on the same mesh (their max difference), and best-of-3 on small levels."""
    from solver import fem

    ndof = 3 * len(nodes)
    with st.stage("assembly"):
        K = fem.assemble_elasticity(nodes, tets, lam, mu)
    out["nnz"] = int(K.nnz)
    if ndof <= opts["skfem_max_dof"]:
        with st.stage("assembly_skfem"):
            K_ref = fem.assemble_elasticity_skfem(nodes, tets, lam, mu)
        out["assembly_max_abs_diff_rel"] = float(abs(K - K_ref).max() / abs(K_ref).max())
        del K_ref
    if ndof <= 1.5e5:  # short stages on a shared machine: also report the best of 3 runs
        best = {}
        for name, fn in (("assembly", fem.assemble_elasticity), ("assembly_skfem", fem.assemble_elasticity_skfem)):
            if name == "assembly_skfem" and ndof > opts["skfem_max_dof"]:
                continue
            runs = []
            for _ in range(3):
                t = time.perf_counter()
                fn(nodes, tets, lam, mu)
                runs.append(time.perf_counter() - t)
            best[name] = min(runs)
        out["assembly_best_of_3"] = best
    return K


def _solve_stages(st: Stages, out: dict, K, fixed, vals, nodes, opts: dict) -> np.ndarray:
    """AMG-CG, and on smaller levels Jacobi-CG and spsolve on the same system; the AMG-CG solution (N, 3) mm."""
    from solver import fem

    ndof = K.shape[0]
    f = np.zeros(ndof)
    settings = fem.SolverSettings(tol=opts["tol"], maxiter=opts["maxiter"])
    with st.stage("amg_cg"):
        u, info = fem.solve_elasticity(K, f, fixed, vals, settings, nodes=nodes)
    out["amg"] = {"iterations": info.iterations, "relative_residual": info.relative_residual,
                  "times": info.times, "levels": info.amg_levels,
                  "operator_complexity": info.amg_operator_complexity}
    st.times["amg_setup"] = info.times.get("amg_setup", float("nan"))
    st.times["amg_solve"] = info.times.get("solve", float("nan"))
    if ndof <= opts["jacobi_max_dof"]:
        js = settings.model_copy(update={"method": "jacobi-cg", "maxiter": opts["jacobi_maxiter"]})
        try:
            with st.stage("jacobi_cg"):
                uj, ij = fem.solve_elasticity(K, f, fixed, vals, js, nodes=nodes)
            out["jacobi"] = {"iterations": ij.iterations, "relative_residual": ij.relative_residual,
                             "converged": True, "max_diff_mm": float(np.abs(uj - u).max())}
        except fem.ConvergenceError as exc:
            out["jacobi"] = {"iterations": exc.info.iterations, "relative_residual": exc.info.relative_residual,
                             "converged": False}
    if ndof <= opts["direct_max_dof"]:
        ds = settings.model_copy(update={"method": "direct"})
        with st.stage("direct"):
            ud, idr = fem.solve_elasticity(K, f, fixed, vals, ds, nodes=nodes)
        out["direct"] = {"relative_residual": idr.relative_residual, "max_diff_mm": float(np.abs(ud - u).max())}
    return u


def _field_stages(st: Stages, out: dict, nodes, tets, u) -> None:
    """Truth fields on the 2.5M-voxel grid and the warp of a CT-like image (scipy and SimpleITK)."""
    from solver import fem
    from solver.grid import Grid
    from solver.truth import truth_fields

    jac = fem.min_jacobian(nodes, tets, u)
    out["min_jacobian"] = float(jac.min())
    out["max_displacement_mm"] = float(np.linalg.norm(u, axis=1).max())
    grid = Grid(size=GRID_SIZE, spacing=tuple(L / s for L, s in zip(BOX_MM, GRID_SIZE)),
                origin=tuple(0.5 * L / s for L, s in zip(BOX_MM, GRID_SIZE)))
    out["n_voxels"] = grid.n_voxels
    with st.stage("truth_fields"):
        tf = truth_fields(nodes, tets, u, grid)
    out["truth_timings"] = tf.timings
    out["truth_meshed_fraction"] = float(tf.meshed_ref.mean())
    img = _ct_like(grid, seed=0)
    with st.stage("warp_map_coordinates"):
        warped = _warp_scipy(img, grid, tf.inverse)
    with st.stage("warp_sitk"):
        warped_sitk = _warp_sitk(img, grid, tf.inverse)
    # the two differ only where y + w(y) leaves the grid (nearest-border vs zero fill)
    idx = grid.physical_to_index(grid.voxel_centers() + tf.inverse)
    inside = np.all((idx >= 0) & (idx <= np.array(grid.size) - 1), axis=-1)
    out["warp_sitk_vs_scipy_max_abs"] = float(np.abs(warped[inside] - warped_sitk[inside]).max())



def _ct_like(grid, seed: int) -> np.ndarray:
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    tex = ndimage.gaussian_filter(rng.normal(size=grid.shape).astype(np.float32), 2.0)
    return (40.0 + 400.0 * tex).astype(np.float32)


def _warp_scipy(img, grid, w) -> np.ndarray:
    from scipy import ndimage

    y = grid.voxel_centers()
    idx = grid.physical_to_index((y + w).reshape(-1, 3))
    coords = idx[:, ::-1].T
    return ndimage.map_coordinates(img, coords, order=1, mode="nearest").reshape(grid.shape).astype(np.float32)


def _warp_sitk(img, grid, w) -> np.ndarray:
    import SimpleITK as sitk

    ref = grid.to_sitk(img)
    disp = sitk.GetImageFromArray(w.astype(np.float64), isVector=True)
    grid.apply_to_sitk(disp)
    tx = sitk.DisplacementFieldTransform(disp)
    out = sitk.Resample(ref, ref, tx, sitk.sitkLinear, 0.0, sitk.sitkFloat32)
    return sitk.GetArrayFromImage(out)


def _child(target, opts, q):
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        q.put(run_level(target, opts))
    except Exception as exc:  # report, do not hang the parent
        import traceback

        q.put({"target_dof": target, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()})


def run(levels, opts) -> list[dict]:
    """Each level in a fresh spawned process whose RSS this process samples every 20 ms."""
    import queue

    import psutil

    ctx = mp.get_context("spawn")
    rows = []
    for target in levels:
        q = ctx.Queue()
        p = ctx.Process(target=_child, args=(target, opts, q))
        p.start()
        proc = psutil.Process(p.pid)
        samples: list[tuple[float, int]] = []
        row = None
        while row is None:
            try:
                samples.append((time.time(), proc.memory_info().rss))
            except psutil.Error:
                pass
            try:
                row = q.get(timeout=0.02)
            except queue.Empty:
                if not p.is_alive():
                    row = {"target_dof": target, "error": f"worker died with exit code {p.exitcode}"}
        p.join()
        if "windows" in row:
            row["peak_rss_gb"] = peaks_from_samples(samples, row["windows"])
            row["pipeline_peak_rss_gb"] = max(row["peak_rss_gb"].get(k, 0.0) for k in PIPELINE)
            row["max_rss_gb"] = float(max(s[1] for s in samples) / 1e9)
        rows.append(row)
        print_row(row)
    return rows


def main(argv=None) -> dict:
    """Run the levels, write the JSON report and its chart, print the summary; the report."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-dof", type=float, default=1e6)
    ap.add_argument("--levels", type=float, nargs="*", default=None, help="explicit DOF targets")
    ap.add_argument("--out", default="results/solver_scaling.json")
    ap.add_argument("--plot", default=None, help="PNG path (default: next to --out)")
    ap.add_argument("--skfem-max-dof", type=float, default=3.5e5, help="scikit-fem's assembly needs ~10 GB at 1M")
    ap.add_argument("--direct-max-dof", type=float, default=1.5e5, help="the 1e5 level has 111k DOF")
    ap.add_argument("--jacobi-max-dof", type=float, default=3.5e5)
    ap.add_argument("--jacobi-maxiter", type=int, default=20000)
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--maxiter", type=int, default=1000)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    levels = args.levels or [d for d in DEFAULT_LEVELS if d <= args.max_dof * 1.0001]
    opts = {"skfem_max_dof": args.skfem_max_dof, "direct_max_dof": args.direct_max_dof,
            "jacobi_max_dof": args.jacobi_max_dof, "jacobi_maxiter": args.jacobi_maxiter,
            "tol": args.tol, "maxiter": args.maxiter}
    rows = run(levels, opts)
    result = {"levels": rows, "summary": summary(rows), "options": opts, "cpu_count": os.cpu_count(),
              "box_mm": BOX_MM, "grid_size": GRID_SIZE}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=1, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))
    png = args.plot or os.path.splitext(args.out)[0] + ".png"
    plot(rows, png)
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out} and {png}")
    return result


if __name__ == "__main__":
    main()
