"""``physreg submit``, ``physreg validate`` and ``physreg run-reference``: the participant client's commands.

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


def _common(p: argparse.ArgumentParser, timeout: bool = True) -> None:
    p.add_argument("--url", default=os.environ.get("PHYSREG_URL", "http://127.0.0.1:8000"),
                   help="service URL (default: $PHYSREG_URL, else %(default)s)")
    p.add_argument("--token", default=None, help="API token (default: $PHYSREG_TOKEN)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--progress", action="store_true",
                   help="show download and upload progress bars even when stdout is not a terminal")
    if timeout:
        p.add_argument("--timeout", type=float, default=900.0,
                       help="seconds to wait for each score (default %(default)s)")


def _declaration(p: argparse.ArgumentParser) -> None:
    p.add_argument("--convention", default="inverse", choices=["inverse", "forward"],
                   help="inverse: fixed = deformed image, moving = reference image (ITK, elastix, ANTs); "
                   "forward: the other way round (default %(default)s)")
    p.add_argument("--frame", default="lps", choices=["lps", "ras"],
                   help="lps: ITK, ANTs, elastix; ras: NiftyReg, nibabel-native (default %(default)s)")
    p.add_argument("--units", default="mm", choices=["mm", "voxel"],
                   help="voxel: VoxelMorph, MONAI, Learn2Reg (default %(default)s)")


def _progress(args) -> bool:
    """Progress bars (on stderr) when stdout is a terminal or --progress asks, never with --json."""
    return bool(args.progress or (sys.stdout.isatty() and not args.json))


def register(sub) -> None:
    """Add ``submit``, ``validate`` and ``run-reference`` to the ``physreg`` sub-parsers."""
    s = sub.add_parser("submit", help="upload a recovered field over HTTP")
    _common(s)
    s.add_argument("--case", required=True, help="case id, e.g. pelvis-quick-c00-exp1")
    s.add_argument("--method", required=True, help="method name on the board (created for your team if absent)")
    s.add_argument("--field", required=True, help="displacement field file (.nii.gz, .mha, .nrrd, .h5, .npz, .npy)")
    _declaration(s)
    s.add_argument("--runtime-s", type=float, default=None, help="declared wall time of the method (default: none)")
    s.add_argument("--wait", action="store_true", help="poll until scored or failed, then print scores and warnings")
    s.set_defaults(func=submit_command)

    v = sub.add_parser("validate", help="dry run on a public case: checks, diagnostics, the score it would get",
                       description="Upload FIELD for a dry run on a public case: the same checks as a submission, "
                       "the diagnostics of its declared reading against the others, and the score it would get. "
                       "Nothing is stored and no daily limit is used. Exits 1 when there is a warning.")
    v.add_argument("field", help="displacement field file")
    v.add_argument("--case", required=True, help="a public case id")
    _declaration(v)
    _common(v, timeout=False)
    v.set_defaults(func=validate_command)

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
    """``physreg submit``: upload a field and print its scores; returns the exit code."""
    import httpx

    from .client import Client, SubmitError, format_scores
    _quiet()
    token = _token(args, "submit")
    if not token:
        return 2
    client = Client(args.url, token, progress=_progress(args))
    try:
        accepted = client.submit(args.case, args.method, args.field, args.convention, args.frame, args.units,
                                 args.runtime_s)
        body = client.wait(accepted["id"], timeout_s=args.timeout) if args.wait else accepted
    except (SubmitError, TimeoutError, httpx.HTTPError, OSError) as exc:
        print(f"physreg submit: {exc}", file=sys.stderr)
        return 1
    page = client.page_url(body["id"])
    if args.json:
        sys.stdout.write(json.dumps({**body, "page_url": page}, sort_keys=True) + "\n")
        return 1 if body.get("status") == "failed" else 0
    if accepted.get("duplicate"):
        print(f"submission {body['id']} already has this file with this declaration (not uploaded again)")
    if "scores" in body:
        print("\n".join(format_scores(body)))  # the warnings in plain words come last
    else:
        print(f"submission {body['id']}: {body['status']}; scores and warnings appear on its page "
              "(or pass --wait)")
    print(f"page: {page}")
    return 1 if body.get("status") == "failed" else 0


def validate_command(args) -> int:
    """``physreg validate``: dry-run an upload against a case; returns the exit code."""
    import httpx

    from .client import Client, SubmitError, format_validation
    _quiet()
    token = _token(args, "validate")
    if not token:
        return 2
    client = Client(args.url, token, progress=_progress(args))
    try:
        report = client.validate(args.case, args.field, args.convention, args.frame, args.units)
    except (SubmitError, httpx.HTTPError, OSError) as exc:
        print(f"physreg validate: {exc}", file=sys.stderr)
        return 1
    if args.json:
        sys.stdout.write(json.dumps(report, sort_keys=True) + "\n")
    else:
        print("\n".join(format_validation(report)))
    return 0 if report["ok"] else 1


def run_reference_command(args) -> int:
    """``physreg run-reference``: run a reference method on cases and submit the fields; returns the exit code."""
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
    client = Client(args.url, token, progress=_progress(args))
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
    """Parse ``argv`` and run one of the participant commands; returns the exit code."""
    p = argparse.ArgumentParser(prog="physreg")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
