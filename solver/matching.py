"""Matching to a day-2 anatomy (paper section 3.1): the ``match`` load's helpers.

``day2_load`` builds the scene load, ``day2_targets`` draws the day-2 label map with the anatomy
generator; ``smooth_offsets`` and ``free_neck`` shape the closest-point Dirichlet data that
``solver.loads.surface_displacements`` computes for it.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from . import labels as L
from .fields import sample_field
from .grid import Grid


def smooth_offsets(nodes: np.ndarray, matched: list, offsets: list, sigma_mm: float) -> list:
    """Gaussian average (``sigma_mm``, cut at 2.5 sigma) of one organ's matched offsets over its outer and
    lumen nodes together: the two sides of a wall and neighbouring nodes get consistent data (raw closest
    points, each side matched on its own, folded 702 tets of the 4 mm quick section-3.1 mesh; 4 mm
    smoothing left 5), at the price of matching less of the target (rectum mean offset 2.7 -> 1.8 mm)."""
    from scipy import sparse
    ids = np.concatenate(matched)
    off = np.concatenate(offsets)
    pts = nodes[ids]
    pairs = cKDTree(pts).query_pairs(2.5 * sigma_mm, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(len(ids))])
    j = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(len(ids))])
    w = np.exp(-0.5 * (np.linalg.norm(pts[i] - pts[j], axis=1) / sigma_mm) ** 2)
    W = sparse.csr_matrix((w, (i, j)), shape=(len(ids),) * 2)
    sm = (W @ off) / np.asarray(W.sum(axis=1))
    cuts = np.cumsum([m.size for m in matched])[:-1]
    return np.split(sm, cuts)


def free_neck(mesh, labels: np.ndarray, grid: Grid, ids: np.ndarray, free_mm: float) -> np.ndarray:
    """``ids`` without the nodes within ``free_mm`` of the prostate (the bladder neck follows it)."""
    if free_mm <= 0 or ids.size == 0 or not (labels == L.PROSTATE).any():
        return ids
    sp = np.asarray(grid.spacing, float)[::-1]
    dp = ndimage.distance_transform_edt(labels != L.PROSTATE, sampling=sp)
    d = sample_field(np.repeat(dp[..., None], 3, axis=-1), grid, mesh.nodes[ids])[:, 0]
    return ids[d > free_mm]


def day2_load(anatomy_params=None, filling_params=None, scale: float = 1.0):
    """A ``MatchLoad``: bladder and rectum matched to the same patient redrawn at ``filling_params``.

    ``anatomy_params`` (a scene.SyntheticAnatomy or its dict) is checked to be synthetic: the day-2
    anatomy is drawn by the generator from the scene's own anatomy (seed, shape, day-1 filling), so
    the load only carries the day-2 filling. ``filling_params``: scene.Filling fields (dict or model).
    """
    from .scene import Filling, MatchLoad, SyntheticAnatomy
    if anatomy_params is not None:
        a = anatomy_params if hasattr(anatomy_params, "kind") else SyntheticAnatomy.model_validate(anatomy_params)
        if a.kind != "synthetic":
            raise ValueError("day-2 anatomies are drawn by the synthetic generator only")
    f = filling_params if isinstance(filling_params, Filling) else Filling.model_validate(filling_params or {})
    return MatchLoad(day2=f, scale=scale)


def day2_targets(scene) -> np.ndarray | None:
    """The day-2 label map a ``match`` load is matched to (None for other loads)."""
    if getattr(scene.load, "kind", None) != "match":
        return None
    from .anatomy import build_day2
    return build_day2(scene).labels
