"""Cost of one viscous-fluid iteration against one SimpleITK Demons iteration, same grid, one run.

    python -m benchmarks.fluid_speed [--size 96 72 88] [--iters 20] [--repeats 3] [--out results/fluid_speed.json]

Target (issue 8): one fluid iteration costs at most 2x one ``DemonsRegistrationFilter`` iteration.
Per-iteration time is (t(1 + n) - t(1)) / n for both, which removes set-up (filter construction,
first allocation); the two are interleaved and the median over repeats is reported, so machine
load hits both alike. Images: smooth random blobs and a smoothly displaced copy, 2 mm voxels.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from .methods.fluid import FluidParams, FluidState, warp


def images(size_xyz, spacing=2.0, seed=0):
    """A (fixed, moving) pair of float32 arrays (Z, Y, X): blobs and a smoothly displaced copy."""
    shape = tuple(reversed(size_xyz))
    rng = np.random.default_rng(seed)
    moving = ndimage.gaussian_filter(rng.normal(size=shape), 3.0)
    moving /= moving.std()
    u = np.stack([ndimage.gaussian_filter(rng.normal(size=shape), 8.0) for _ in range(3)], -1)
    u *= 2.0 * spacing / np.abs(u).max()
    fixed = warp(moving, np.moveaxis(u, -1, 0), (spacing,) * 3)
    return fixed.astype(np.float32), moving.astype(np.float32)


def demons_time(fixed, moving, spacing, n):
    """Seconds for ``n`` SimpleITK demons iterations on (fixed, moving) (Z, Y, X) arrays at isotropic ``spacing`` mm."""
    f = sitk.GetImageFromArray(fixed)
    m = sitk.GetImageFromArray(moving)
    for im in (f, m):
        im.SetSpacing((spacing,) * 3)
    filt = sitk.DemonsRegistrationFilter()
    filt.SetNumberOfIterations(n)
    filt.SetStandardDeviations(1.5)
    t = time.perf_counter()
    filt.Execute(f, m)
    return time.perf_counter() - t


def fluid_time(fixed, moving, spacing, n):
    """Seconds for ``n`` viscous-fluid steps (FluidState) on the same pair, default parameters."""
    t = time.perf_counter()
    st = FluidState(fixed, moving, np.zeros(fixed.shape + (3,), np.float32), (spacing,) * 3, FluidParams())
    for _ in range(n):
        st.step()
    return time.perf_counter() - t


def per_iteration(fn, fixed, moving, spacing, n):
    """Seconds per iteration of ``fn``: (time of 1 + n) minus (time of 1), over n, so set-up cancels."""
    return (fn(fixed, moving, spacing, 1 + n) - fn(fixed, moving, spacing, 1)) / n


def main(argv=None) -> int:
    """Time both methods per iteration on a smooth phantom pair; writes ``--out`` JSON, returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, nargs=3, default=[96, 72, 88], help="grid X Y Z (default: pelvis-v1's)")
    ap.add_argument("--spacing", type=float, default=2.0)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="results/fluid_speed.json")
    args = ap.parse_args(argv)
    fixed, moving = images(args.size, args.spacing)
    d, f = [], []
    for _ in range(args.repeats):
        d.append(per_iteration(demons_time, fixed, moving, args.spacing, args.iters))
        f.append(per_iteration(fluid_time, fixed, moving, args.spacing, args.iters))
    res = {"size_xyz": args.size, "spacing_mm": args.spacing, "iterations": args.iters, "repeats": args.repeats,
           "demons_s_per_iter": d, "fluid_s_per_iter": f,
           "demons_median_s": statistics.median(d), "fluid_median_s": statistics.median(f),
           "ratio_fluid_over_demons": statistics.median(f) / statistics.median(d), "target_ratio": 2.0,
           "sitk_threads": sitk.ProcessObject.GetGlobalDefaultNumberOfThreads(), "cpus": os.cpu_count(),
           "load_avg_1m": os.getloadavg()[0], "python": platform.python_version(),
           "simpleitk": sitk.Version.VersionString(), "numpy": np.__version__}
    res["passes"] = res["ratio_fluid_over_demons"] <= 2.0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"grid {args.size}: demons {1e3 * res['demons_median_s']:.1f} ms/iter, fluid "
          f"{1e3 * res['fluid_median_s']:.1f} ms/iter, ratio {res['ratio_fluid_over_demons']:.2f} "
          f"(target <= 2; load {res['load_avg_1m']:.1f}) -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
