"""One registration trial, isolated: run a method on a case in a child process, score it there,
and come back with a record, whatever happens (an exception or a timeout is a failed record with
its reason; the harness never crashes).
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
import traceback
from pathlib import Path

import numpy as np

FAIL_REL = 0.5     # failure: prostate ε_abs above this fraction of the prostate's mean |u|
FAIL_FOLD = 0.01   # ... or more than this fraction of folded voxels (domain)


def _summary(scores: dict) -> dict:
    out = {}
    for region, m in scores.items():
        out[region] = {"eps_abs_mean": m["eps_abs"]["mean"], "eps_abs_std": m["eps_abs"]["std"],
                       "eps_abs_p95": m["eps_abs"]["p95"], "eps_rel_mean": m["eps_rel"]["mean"],
                       "eps_rel_std": m["eps_rel"]["std"], "truth_disp_mean": m["truth_disp"]["mean"],
                       "fold_fraction": m["fold_fraction"]["mean"]}
    return out


NOISE_MODELS = ("ct", "white")


def added_noise(case, noise_sd: float, seed: int, model: str = "ct") -> np.ndarray:
    """Noise of standard deviation ``noise_sd`` (HU) for the case's deformed image, float32 (Z,Y,X).

    ``ct``: the case's own acquisition-noise model (``scene.image``: ramp-filtered noise power
    spectrum, or Gaussian-correlated), as the phantom adds it to every image; ``white``: independent
    per voxel. Each ``seed`` is its own realisation."""
    from solver.anatomy import acquisition_noise
    if model not in NOISE_MODELS:
        raise ValueError(f"noise model {model!r}: use one of {NOISE_MODELS}")
    rng, grid = np.random.default_rng(seed), case.truth.grid
    if model == "white":
        return acquisition_noise(grid.shape, grid, noise_sd, 0.0, rng, "white")
    im = case.scene.get("image") or {}
    return acquisition_noise(grid.shape, grid, noise_sd, float(im.get("noise_corr_mm", 0.0)), rng,
                             im.get("noise_nps", "ramp"), float(im.get("noise_cutoff", 1.0)))


def _child(conn, bundle: str, method: str, params: dict, noise_sd: float, seed: int, noise_model: str) -> None:
    try:
        import SimpleITK as sitk

        from .. import methods
        from ..local import LocalCase
        case = LocalCase.open(bundle)
        deformed = case.deformed
        if noise_sd > 0:
            arr = sitk.GetArrayFromImage(deformed) + added_noise(case, noise_sd, seed, noise_model)
            noisy = sitk.GetImageFromArray(arr)
            noisy.CopyInformation(deformed)
            deformed = noisy
        res = methods.run(method, case.reference, deformed, params)
        arr = sitk.GetArrayFromImage(res.field)
        finite = bool(np.isfinite(arr).all())
        scores = _summary(case.score(np.nan_to_num(arr))) if finite else {}
        conn.send({"status": "ok", "runtime_s": res.runtime_s, "finite": finite, "scores": scores,
                   "params": res.params, "info": json.loads(json.dumps(res.info, default=str))})
    except BaseException as exc:  # reported, not raised
        conn.send({"status": "failed", "reason": f"{type(exc).__name__}: {exc}",
                   "traceback": traceback.format_exc(limit=3)})
    finally:
        conn.close()


def trial(bundle: str | os.PathLike, method: str, params: dict | None = None, timeout_s: float = 600.0,
          noise_sd: float = 0.0, seed: int = 0, noise_model: str = "ct") -> dict:
    """Run and score one (case, method, params) in a child process; always returns a record."""
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    t0 = time.perf_counter()
    proc = ctx.Process(target=_child, args=(child, str(bundle), method, params or {}, noise_sd, seed, noise_model),
                       daemon=True)
    proc.start()
    child.close()
    rec = {"status": "failed", "reason": "no result"}
    if parent.poll(timeout_s):
        try:
            rec = parent.recv()
        except EOFError:
            rec = {"status": "failed", "reason": f"child exited with code {proc.exitcode} (crash)"}
    else:
        proc.terminate()
        rec = {"status": "timeout", "reason": f"no result within {timeout_s:g} s"}
    proc.join(5)
    if proc.is_alive():
        proc.kill()
    rec.update(method=method, case=Path(bundle).stem, noise_sd=noise_sd, wall_s=time.perf_counter() - t0)
    if noise_sd > 0:
        rec.update(noise_model=noise_model, noise_seed=seed)
    rec.setdefault("params", params or {})
    return rec


def failure(rec: dict) -> str | None:
    """Why a trial counts as a failure (issue 8's definition), or None."""
    if rec["status"] != "ok":
        return rec.get("reason", rec["status"])
    if not rec["finite"]:
        return "non-finite field"
    p = rec["scores"].get("prostate")
    if p and p["eps_abs_mean"] > FAIL_REL * p["truth_disp_mean"]:
        return f"prostate eps_abs {p['eps_abs_mean']:.2f} mm > {FAIL_REL:.0%} of mean |u| {p['truth_disp_mean']:.2f} mm"
    fold = rec["scores"]["domain"]["fold_fraction"]
    if fold is not None and fold > FAIL_FOLD:
        return f"folding {100 * fold:.1f}% > {100 * FAIL_FOLD:.0f}%"
    return None


def write_json(path: str | os.PathLike, obj) -> Path:
    """Write ``obj`` as sorted, indented JSON (parents created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1, sort_keys=True, default=str))
    return path


def case_id(suite: str, anatomy: int, tag: str) -> str:
    """The suite's case id of anatomy ``anatomy`` and case ``tag`` (exp1, exp2, ladder-x2, ...)."""
    return f"{suite}-c{anatomy:02d}-{tag}"


def bundle_path(data_dir: str | os.PathLike, suite: str, cid: str) -> Path:
    """``<data_dir>/cases/<suite>/<case_id>.h5``."""
    return Path(data_dir) / "cases" / suite / f"{cid}.h5"


def ensure_cases(data_dir: str | os.PathLike, suite: str, case_ids: list[str], scenes=None) -> dict[str, Path]:
    """Bundles for the given case ids, building only those missing (from the suite's scenes, or
    from ``scenes`` given as Scene objects for cases outside the suite)."""
    from solver.pipeline import build_case
    from solver.suites import suite_scenes
    known = {sc.case_id: sc for sc in (scenes or suite_scenes(suite))}
    out = {}
    for cid in case_ids:
        path = bundle_path(data_dir, suite, cid)
        if not path.exists():
            build_case(known[cid], Path(data_dir) / "cases", progress=False)
        out[cid] = path
    return out
