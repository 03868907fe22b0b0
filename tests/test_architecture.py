"""Import rules of DESIGN.md "Package boundaries", checked with import-linter and grimp, and the
one-line docstring every public function carries (issue 11).

The contracts live in pyproject.toml ([tool.importlinter]); a negative control shows the same
checker breaks on a tree that violates them, so the test can fail.
"""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import grimp
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("physreg", "solver", "service", "benchmarks")
DOCSTRING_PACKAGES = ("physreg", "solver", "service", "benchmarks")


def _lint_imports(cwd: Path, env_path: str) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert exe, "lint-imports (import-linter) is not installed: pip install -e '.[test]'"
    return subprocess.run([exe, "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": env_path})


def test_import_contracts_hold():
    r = _lint_imports(REPO, str(REPO))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def test_import_contracts_catch_a_violation(tmp_path):
    """Negative control: solver importing service, and service importing benchmarks, are reported broken."""
    for pkg, body in {"physreg": "", "solver": "import service.api\n", "service": "import benchmarks\n",
                      "benchmarks": "import solver\n"}.items():
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
        (tmp_path / pkg / "api.py").write_text(body)
    conf = (REPO / "pyproject.toml").read_text()
    (tmp_path / "pyproject.toml").write_text(conf[conf.index("\n[tool.importlinter]\n"):])
    r = _lint_imports(tmp_path, str(tmp_path))
    assert r.returncode != 0
    assert "BROKEN" in r.stdout and "solver.api -> service.api" in r.stdout
    assert "service.api -> benchmarks" in r.stdout


def _module_cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    mods = sorted(graph.modules)
    index = {m: i for i, m in enumerate(mods)}
    edges = [(index[a], index[b]) for a in mods for b in graph.find_modules_directly_imported_by(a) if b in index]
    # a package's __init__ importing its own submodules is the re-export idiom, not a cycle
    edges = [(a, b) for a, b in edges if not mods[b].startswith(mods[a] + ".")]
    if not edges:
        return []
    i, j = np.array(edges).T
    adj = coo_matrix((np.ones(len(i)), (i, j)), shape=(len(mods), len(mods)))
    n, lab = connected_components(adj, directed=True, connection="strong")
    groups = [[mods[k] for k in np.flatnonzero(lab == g)] for g in range(n)]
    return [g for g in groups if len(g) > 1]


def test_no_import_cycles():
    sys.path.insert(0, str(REPO))
    try:
        graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    finally:
        sys.path.remove(str(REPO))
    assert _module_cycles(graph) == []


def test_cycle_finder_finds_a_cycle(tmp_path, monkeypatch):
    pkg = tmp_path / "cyc"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from cyc import b\n")
    (pkg / "b.py").write_text(textwrap.dedent("""
        def f():
            from cyc import a  # a lazy import still closes the cycle
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    assert _module_cycles(grimp.build_graph("cyc", cache_dir=None)) == [["cyc.a", "cyc.b"]]


def _undocumented(source: str) -> list[str]:
    """Public functions of a module (module level and in classes, not closures) without a docstring."""
    out = []

    def visit(node, prefix: str) -> None:
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, ast.ClassDef):
                visit(ch, f"{prefix}{ch.name}.")
            elif isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if not ch.name.startswith("_") and ast.get_docstring(ch) is None:
                    out.append(f"{prefix}{ch.name}")
    visit(ast.parse(source), "")
    return out


def test_public_functions_have_a_docstring():
    missing = [f"{p.relative_to(REPO)}:{name}" for pkg in DOCSTRING_PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))
               for name in _undocumented(p.read_text())]
    assert missing == []


def test_docstring_check_finds_a_missing_one():
    src = textwrap.dedent('''
        def a():
            """Documented."""
        def b(): ...
        def _c(): ...
        class K:
            def m(self):
                def closure(): ...
            async def n(self): ...
    ''')
    assert _undocumented(src) == ["b", "K.m", "K.n"]
