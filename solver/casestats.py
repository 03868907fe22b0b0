"""Strain and case statistics of a solved pelvis case (the bundle's ``stats``).

The linearised strain per tet, its volume-weighted percentiles, and the ``stats`` dict a case
bundle records: sizes, solve figures, mesh quality, det F, strain regime, motion, loads and the
discretization report, with the warnings a user should see.
"""
from __future__ import annotations

import numpy as np

from solver.anatomy import AnatomyVolume

LINEAR_STRAIN_LIMIT = 0.15   # linear elasticity is honest up to about 10-15 % strain (volume p99 tested)


def element_strain(nodes: np.ndarray, tets: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Max |principal strain| of the linearised strain per element (M,)."""
    p = nodes[tets]
    D0 = np.transpose(p[:, 1:] - p[:, :1], (0, 2, 1))      # columns x_a - x_0
    q = u[tets]
    Du = np.transpose(q[:, 1:] - q[:, :1], (0, 2, 1))
    G = Du @ np.linalg.inv(D0)                                # grad u
    eps = 0.5 * (G + np.transpose(G, (0, 2, 1)))
    return np.abs(np.linalg.eigvalsh(eps)).max(axis=1)


def tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Unsigned volume per tet (M,), in the units of ``nodes`` cubed."""
    return np.abs(np.linalg.det(nodes[tets[:, 1:]] - nodes[tets[:, :1]])) / 6.0


def volume_percentile(values: np.ndarray, nodes: np.ndarray, tets: np.ndarray, q: float = 0.99) -> float:
    """Volume-weighted ``q`` quantile of a per-element quantity."""
    vol = tet_volumes(nodes, tets)
    order = np.argsort(values)
    cum = np.cumsum(vol[order]) / vol.sum()
    return float(values[order][min(np.searchsorted(cum, q), values.size - 1)])


def strain_stats(nodes: np.ndarray, tets: np.ndarray, u: np.ndarray) -> tuple[dict, list[str]]:
    """Strain regime figures of a field on ``tets`` and the warning if linear elasticity is not honest there."""
    strain = element_strain(nodes, tets, u)
    vol = tet_volumes(nodes, tets)
    p99 = volume_percentile(strain, nodes, tets, 0.99)
    frac_over = float(vol[strain > LINEAR_STRAIN_LIMIT].sum() / vol.sum())
    linear_ok = p99 <= LINEAR_STRAIN_LIMIT
    warnings = []
    if not linear_ok:
        warnings.append(f"principal strain above {LINEAR_STRAIN_LIMIT} in {100 * frac_over:.1f}% of the volume "
                        f"(volume p99 {p99:.3f}, max {strain.max():.3f}): linear elasticity is not honest there")
    return {"max_principal_strain": float(strain.max()), "p99_principal_strain": p99,
            "strain_over_limit_volume_fraction": frac_over, "strain_limit": LINEAR_STRAIN_LIMIT,
            "linear_regime": bool(linear_ok)}, warnings


def case_stats(sol, anat: AnatomyVolume, dice: dict, level_report: dict, materials: dict) -> dict:
    """The ``stats`` of a case from its shipped ``levels.Solution`` and the level report."""
    from solver.fem import locking_warning, mesh_quality, min_jacobian
    mesh = sol.mesh
    detj = min_jacobian(mesh.nodes, mesh.tets, sol.u)
    umag = np.linalg.norm(sol.u, axis=1)
    on_prost = mesh.sets.get("prostate", np.zeros(0, int))
    warnings = []
    folded = bool((detj <= 0).any())
    if folded:
        warnings.append(f"the load folds the mesh: {int((detj <= 0).sum())} elements with det(I+grad u) <= 0")
    roi = mesh.tets if mesh.in_roi is None else mesh.tets[mesh.in_roi]  # not the box padding
    strain, strain_warnings = strain_stats(mesh.nodes, roi, sol.u)
    warnings += strain_warnings
    if level_report.get("warning"):
        warnings.append(level_report["warning"])
    lw = locking_warning([float(materials[int(m)].nu) for m in np.unique(mesh.material)])
    return {
        "dof": int(3 * mesh.n_nodes),
        "n_nodes": mesh.n_nodes, "n_tets": mesh.n_tets,
        "iterations": int(sol.solve["iterations"]), "residual": float(sol.solve["relative_residual"]),
        "solve": sol.solve,
        "mesh": mesh.info, "mesh_quality": mesh_quality(mesh.nodes, mesh.tets), "mesh_label_dice": dice,
        "min_det_jacobian": float(detj.min()), "folding": folded,
        **strain,
        "max_displacement_mm": float(umag.max()),
        "prostate_max_displacement_mm": float(umag[on_prost].max()) if on_prost.size else None,
        "prostate_mean_displacement_mm": float(umag[on_prost].mean()) if on_prost.size else None,
        "discretization": level_report,
        "estimated_discretization_error_mm": level_report.get("estimate_mm"),
        "loads": sol.bc.info,
        "anatomy": anat.params,
        "warnings": warnings + ([lw] if lw else []),
    }
