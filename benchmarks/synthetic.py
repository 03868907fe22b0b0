"""Synthetic cases for the service benchmarks and fault tests: an analytic affine truth whose inverse
is exact, on a grid of any size, with a few labelled organs. No FEM solve, so the set-up is cheap."""
from __future__ import annotations

import numpy as np


def make_case(size, case_id: str, suite: str, visibility: str):
    """An analytic case: u = A x + t (its inverse is exact and affine), a few labelled organs."""
    from solver.bundle import CaseBundle
    from solver.grid import Grid

    grid = Grid(size=size, spacing=(1.5, 1.5, 2.0), origin=(-0.75 * size[0], -0.75 * size[1], -1.0 * size[2]))
    A = np.array([[0.03, 0.01, 0.0], [-0.01, 0.02, 0.005], [0.0, 0.004, -0.025]])
    t = np.array([1.5, -2.0, 0.8])
    x = grid.voxel_centers(np.float32)
    u = (x @ A.T.astype(np.float32) + t.astype(np.float32)).astype(np.float32)
    M = np.linalg.inv(np.eye(3) + A)
    w = (x @ (M - np.eye(3)).T.astype(np.float32) - (M @ t).astype(np.float32)).astype(np.float32)
    r = np.linalg.norm(x / (0.5 * np.asarray(grid.size) * np.asarray(grid.spacing)), axis=-1)
    labels = np.where(r < 0.9, 1, 0).astype(np.uint8)
    for lid, centre, rad in ((3, (0.0, 0.1, 0.0), 0.2), (4, (0.0, -0.3, 0.1), 0.25), (5, (0.0, 0.45, 0.0), 0.15)):
        labels[np.linalg.norm(x / (0.5 * np.asarray(grid.size) * np.asarray(grid.spacing)) - centre, axis=-1) < rad] = lid
    del x, r
    return CaseBundle(case_id=case_id, suite=suite, grid=grid,
                      labels_table={0: "outside", 1: "soft_tissue", 3: "prostate", 4: "bladder", 5: "rectum"},
                      reference_image=labels.astype(np.float32) * 40.0, reference_labels=labels,
                      deformed_image=labels.astype(np.float32) * 40.0, deformed_labels=labels.copy(),
                      forward=u, inverse=w, valid=labels > 0,
                      scene={"suite": suite, "case_id": case_id, "split": "test", "visibility": visibility,
                             "load": {"kind": "affine", "scale": 1.0}},
                      stats={"analytic": "affine"}, solver_version="benchmark",
                      mesh_nodes=np.zeros((4, 3)), mesh_tets=np.array([[0, 1, 2, 3]]), mesh_material=np.array([1]),
                      mesh_displacement=np.zeros((4, 3)), mesh_constrained=np.array([0]),
                      mesh_loaded=np.array([], int),
                      material_table={"1": {"name": "soft_tissue", "E_kPa": 10.0, "nu": 0.45}})
