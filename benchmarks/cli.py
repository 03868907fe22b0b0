"""``physreg submit`` and ``physreg run-reference``: the participant client's commands.

Registered through the ``physreg.commands`` entry point (``register(sub)``); also runnable as
``python -m benchmarks.cli ...``. Heavy imports (SimpleITK, the methods) happen in the handlers.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=os.environ.get("PHYSREG_URL", "http://127.0.0.1:8000"),
                   help="service URL (default: $PHYSREG_URL or %(default)s)")
    p.add_argument("--token", default=None, help="API token (default: $PHYSREG_TOKEN)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds to wait for each score (default %(default)s)")


def register(sub) -> None:
    """Add ``submit`` and ``run-reference`` to the ``physreg`` sub-parsers."""
    s = sub.add_parser("submit", help="upload a recovered field over HTTP")
    _common(s)
    s.add_argument("--case", required=True)
    s.add_argument("--method", required=True)
    s.add_argument("--field", required=True)
    s.add_argument("--convention", default="inverse", choices=["inverse", "forward"])
    s.add_argument("--frame", default="lps", choices=["lps", "ras"])
    s.add_argument("--units", default="mm", choices=["mm", "voxel"])
    s.add_argument("--runtime-s", type=float, default=None)
    s.add_argument("--wait", action="store_true", help="poll until scored or failed, then print scores and warnings")
    s.set_defaults(func=submit_command)

    r = sub.add_parser("run-reference", help="run a reference registration method on a suite's cases and submit")
    r.add_argument("method", help="identity, demons, diffeomorphic-demons, symmetric-demons, fluid-like-demons, "
                   "level-set, viscous-fluid, ants-syn, elastix-bspline")
    _common(r)
    r.add_argument("--suite", default=None, help="run on every case of this suite")
    r.add_argument("--case", action="append", default=None, help="a case id (repeatable); instead of --suite")
    r.add_argument("--params", default=None, help="method parameters as JSON, e.g. '{\"iterations\": 80}'")
    r.add_argument("--name", default=None, help="method name on the board (default: METHOD, or METHOD-<hash> "
                   "when --params differ from the defaults)")
    r.add_argument("--cache", default=None, help="download cache (default: $PHYSREG_CACHE or ~/.cache/physreg)")
    r.add_argument("--no-wait", action="store_true", help="upload and return without waiting for scores")
    r.set_defaults(func=run_reference_command)


def _quiet() -> None:
    for name in ("httpx", "httpcore"):
        logging.getLogger(name).setLevel(logging.WARNING)


def _token(args, cmd: str) -> str | None:
    token = args.token or os.environ.get("PHYSREG_TOKEN")
    if not token:
        print(f"physreg {cmd}: no token; pass --token or set PHYSREG_TOKEN "
              "(physreg admin create-team NAME prints one)", file=sys.stderr)
    return token


def submit_command(args) -> int:
    import httpx

    from .client import Client, SubmitError, format_scores
    _quiet()
    token = _token(args, "submit")
    if not token:
        return 2
    client = Client(args.url, token, progress=sys.stderr.isatty())
    try:
        body = client.submit(args.case, args.method, args.field, args.convention, args.frame, args.units,
                             args.runtime_s)
        if args.wait:
            body = client.wait(body["id"], timeout_s=args.timeout)
    except (SubmitError, TimeoutError, httpx.HTTPError, OSError) as exc:
        print(f"physreg submit: {exc}", file=sys.stderr)
        return 1
    if args.json:
        sys.stdout.write(json.dumps(body, sort_keys=True) + "\n")
    elif "scores" in body:
        print("\n".join(format_scores(body)))
    else:
        print(f"submission {body['id']}: {body['status']}" + (" (duplicate)" if body.get("duplicate") else ""))
    return 1 if body.get("status") == "failed" else 0


def run_reference_command(args) -> int:
    import httpx

    from .client import Client, SubmitError
    from .reference import ReferenceRunError, run_reference
    _quiet()
    token = _token(args, "run-reference")
    if not token:
        return 2
    if not args.suite and not args.case:
        print("physreg run-reference: pass --suite NAME or --case ID", file=sys.stderr)
        return 2
    try:
        params = json.loads(args.params) if args.params else {}
    except json.JSONDecodeError as exc:
        print(f"physreg run-reference: --params is not JSON: {exc}", file=sys.stderr)
        return 2
    client = Client(args.url, token, progress=sys.stderr.isatty() and not args.json)
    try:
        out = run_reference(client, args.method, params, suite=args.suite, cases=args.case, name=args.name,
                            cache=Path(args.cache) if args.cache else None, wait=not args.no_wait,
                            timeout_s=args.timeout, echo=None if args.json else print)
    except (ReferenceRunError, SubmitError, TimeoutError, httpx.HTTPError, OSError) as exc:
        print(f"physreg run-reference: {exc}", file=sys.stderr)
        return 1
    if args.json:
        sys.stdout.write(json.dumps(out, sort_keys=True) + "\n")
    failed = [s for s in out["submissions"] if s.get("status") == "failed"]
    return 1 if failed or out.get("errors") else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="physreg")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
