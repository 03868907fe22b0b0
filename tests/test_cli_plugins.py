"""The ``physreg`` loader: every sub-command comes from an entry point of the package that owns it."""
from __future__ import annotations

import argparse
import subprocess
import sys
from importlib.metadata import EntryPoint, entry_points

import pytest

from physreg.cli import GROUP, build_parser

OWNERS = {"solver": {"build", "build-suite", "verify"}, "service": {"serve", "worker", "admin"},
          "benchmarks": {"submit", "run-reference"}}


def _commands(parser: argparse.ArgumentParser) -> set[str]:
    return set(next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices)


def test_each_package_registers_its_own_commands():
    eps = {e.name: e for e in entry_points(group=GROUP)}
    assert set(eps) == set(OWNERS)
    for name, commands in OWNERS.items():
        assert eps[name].value == f"{name}.cli:register"
        assert commands <= _commands(build_parser([eps[name]]))


def test_physreg_help_lists_every_plugin_command():
    out = subprocess.run([sys.executable, "-m", "physreg", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for commands in OWNERS.values():
        for c in commands:
            assert c in out.stdout


def test_a_command_without_handler_is_refused(tmp_path, monkeypatch):
    (tmp_path / "badplug.py").write_text("def register(sub):\n    sub.add_parser('nohandler')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    ep = EntryPoint(name="bad", value="badplug:register", group=GROUP)
    with pytest.raises(RuntimeError, match="without a handler"):
        build_parser([ep])


def test_verify_help_does_not_load_the_web_stack():
    code = ("import sys; from physreg.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('fastapi', 'sqlalchemy', 'matplotlib', 'SimpleITK') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


def test_version_and_defaults_in_help():
    out = subprocess.run([sys.executable, "-m", "physreg", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("physreg ")
    out = subprocess.run([sys.executable, "-m", "physreg", "serve", "--help"], capture_output=True, text=True,
                         timeout=60)
    assert "(default: 127.0.0.1)" in out.stdout and "(default: 8000)" in out.stdout
