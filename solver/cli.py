"""The solver's ``physreg`` sub-commands: ``build``, ``build-suite``, ``build-worker`` and ``verify`` (plug-in, see
physreg.cli)."""
from __future__ import annotations

import sys


def _build_suite(args) -> int:
    from .suites import build_suite_command

    jobs = getattr(args, "jobs", 1)
    if jobs < 1:
        sys.stderr.write(f"error: --jobs must be at least 1 (got {jobs})\n")
        return 2
    if args.distributed and jobs > 1:
        sys.stderr.write("error: --jobs sets local worker processes; with --distributed, start `physreg "
                         "build-worker` processes instead\n")
        return 2
    if not args.distributed:
        if jobs == 1:
            return build_suite_command(args)
        from functools import partial

        from .build_coordinator import LocalPool, build_suite_distributed
        return build_suite_command(args, builder=partial(build_suite_distributed, app=LocalPool(jobs)))
    from .build_coordinator import build_suite_distributed
    from .distributed import BrokerMissingError, settings

    try:
        settings()
    except BrokerMissingError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    return build_suite_command(args, builder=build_suite_distributed)


def _build_worker(args) -> int:
    from .distributed import BrokerMissingError, run_worker

    try:
        return run_worker(concurrency=args.concurrency, hostname=args.hostname)
    except BrokerMissingError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2


def _build(args) -> int:
    from .pipeline import build_command

    return build_command(args)


def _verify(args) -> int:
    from .verify import verify_command

    return verify_command(args)


def register(sub) -> None:
    """Add the solver's sub-commands to the argparse sub-parsers action ``sub``."""
    s = sub.add_parser("build-suite", help="precompute a named suite of cases")
    s.add_argument("name", help="suite name, e.g. pelvis-quick or pelvis-v1")
    s.add_argument("--out", default=None, help="output folder (default <DATA_DIR>/cases)")
    s.add_argument("--force", action="store_true", help="rebuild cases that already exist")
    s.add_argument("--json", action="store_true", help="print one JSON summary object")
    s.add_argument("--public-only", action="store_true",
                   help="build the public split only (the same bundles as a full build; no hidden split, no secret)")
    s.add_argument("--jobs", type=int, default=1,
                   help="cases built at once by local worker processes (default 1: in this process; each "
                        "process of a 2 mm suite peaks at about 5 GB)")
    s.add_argument("--distributed", action="store_true",
                   help="one Celery task per case on PHYSREG_BROKER_URL, built by `physreg build-worker` processes")
    s.set_defaults(func=_build_suite)

    s = sub.add_parser("build-worker", help="build cases of `build-suite --distributed` (Celery, PHYSREG_BROKER_URL)")
    s.add_argument("--concurrency", type=int, default=1, help="cases built at once (1: solo pool)")
    s.add_argument("--hostname", default=None, help="Celery node name (default build-<pid>@<host>)")
    s.set_defaults(func=_build_worker)

    s = sub.add_parser("build", help="build one case from a scene file (YAML or JSON)")
    s.add_argument("scene")
    s.add_argument("--out", required=True, help="output folder; the bundle goes to OUT/<suite>/<case_id>.h5")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_build)

    s = sub.add_parser("verify", help="physics verification; exits non-zero on failure")
    s.add_argument("--json", action="store_true")
    s.add_argument("--quick", action="store_true", help="coarse levels only (as the tests run them)")
    s.add_argument("--plot", default=None,
                   help="write the Lamé convergence chart to this PNG (and the pelvis chart beside it)")
    s.set_defaults(func=_verify)
