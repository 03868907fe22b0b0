"""``physreg``: one entry point whose sub-commands come from plug-ins (DESIGN.md, "Command line").

Each package registers its own commands through the entry-point group ``physreg.commands``, as
pytest and Flask plug-ins do: an entry point names a callable ``register(sub)`` that adds its
parsers to the argparse sub-parsers action ``sub`` and sets ``func=handler`` on each, where
``handler(args) -> int`` is the exit code. This loader imports no package's CLI by name, and the
packages import neither this loader nor each other's CLI. Handlers import their implementation
lazily, so ``physreg verify`` never loads the web stack and ``physreg serve`` never loads matplotlib.
"""
from __future__ import annotations

import argparse
import logging
import sys
from importlib.metadata import PackageNotFoundError, entry_points, version

GROUP = "physreg.commands"
# Libraries that log a line per request or per plug-in at INFO; shown with -v only.
# (Celery's own INFO lines, e.g. "ready.", stay: operators and tests wait for them.)
QUIET_LOGGERS = ("httpx", "httpcore", "alembic", "urllib3", "matplotlib", "PIL", "h5py", "asyncio", "multipart",
                 "python_multipart")
log = logging.getLogger(__name__)


def _version() -> str:
    try:
        return version("physreg-bench")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown (not installed)"


class DefaultsFormatter(argparse.HelpFormatter):
    """Shows each option's default, unless its help already names one or it has none worth showing."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)".strip()


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Every option's help shows its default, in every sub-command a plug-in added."""
    parser.formatter_class = DefaultsFormatter
    for action in parser._actions:
        if action.help is None and action.option_strings and action.default not in (None, False):
            action.help = "(default: %(default)s)"
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _show_defaults(child)


def build_parser(plugins=None) -> argparse.ArgumentParser:
    """The top-level parser with every registered plug-in's sub-commands (``plugins``: entry points, default all)."""
    p = argparse.ArgumentParser(prog="physreg", description="PhysReg Bench: physically based registration benchmark")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging, library loggers included")
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    eps = sorted(entry_points(group=GROUP) if plugins is None else plugins, key=lambda e: e.name)
    if not eps:
        raise SystemExit(f"physreg: no sub-command is registered in entry-point group {GROUP!r}; "
                         "reinstall the package (pip install -e .)")
    for ep in eps:
        before = set(sub.choices)
        ep.load()(sub)
        for name in set(sub.choices) - before:
            if sub.choices[name].get_default("func") is None:
                raise RuntimeError(f"plug-in {ep.name!r} ({ep.value}) registered {name!r} without a handler (func)")
    _show_defaults(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the ``physreg`` subcommand registered for it; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if not args.verbose:
        for name in QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
