"""The package's public face: every name in ``solver.__all__`` and ``solver.fem.__all__`` resolves,
and ``import solver`` alone loads none of the heavy submodules."""
import subprocess
import sys

import solver
from solver import fem


def test_every_public_name_resolves_to_its_owner():
    for name in solver.__all__:
        obj = getattr(solver, name)
        assert obj.__module__.startswith("solver."), (name, obj.__module__)
    for name in fem.__all__:
        assert hasattr(fem, name), name


def test_import_solver_is_lazy():
    code = "import sys, solver; print(sorted(m for m in sys.modules if m.startswith('solver.')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
