"""PhysReg Bench phantom engine: scenes, meshes, FEM, truth fields and case bundles.

Numerics and physics only: nothing here imports web or database code.

The package's public face is ``__all__`` below: ``from solver import Scene, simulate`` works, and
each name is imported from its owner on first use (PEP 562), so ``import solver`` stays cheap and
``physreg serve`` never loads the mesher or matplotlib through it. Submodules remain importable
for everything else (``solver.fem`` is the FEM engine's own face).
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_OWNERS = {
    "Scene": "solver.scene", "SceneError": "solver.scene",
    "Grid": "solver.grid",
    "CaseBundle": "solver.bundle", "BundleError": "solver.bundle", "read_bundle": "solver.bundle",
    "write_bundle": "solver.bundle",
    "SimulatedCase": "solver.pipeline", "simulate": "solver.pipeline", "build_case": "solver.pipeline",
    "CaseTruth": "solver.scoring", "score_field": "solver.scoring",
    "ConvergenceError": "solver.linsolve", "SolverSettings": "solver.linsolve", "solve_elasticity": "solver.linsolve",
}
__all__ = sorted(_OWNERS)


def __getattr__(name: str):
    """The public name ``name`` from its owning module (imported on first use)."""
    if name in _OWNERS:
        value = getattr(importlib.import_module(_OWNERS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'solver' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
