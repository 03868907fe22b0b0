"""The participant's ``physreg`` sub-commands: ``submit`` and ``run-reference`` (plug-in, see physreg.cli).

They talk to the service over its public HTTP API only, as any participant does.
"""
from __future__ import annotations

import os

DEFAULT_URL = "http://127.0.0.1:8000"


def _client(args) -> int:
    from .client import client_command

    return client_command(args)


def _common(p) -> None:
    p.add_argument("--url", default=os.environ.get("PHYSREG_URL", DEFAULT_URL),
                   help=f"service base URL (default $PHYSREG_URL or {DEFAULT_URL})")
    p.add_argument("--token", default=None, help="API token (default: $PHYSREG_TOKEN)")
    p.add_argument("--json", action="store_true")


def register(sub) -> None:
    """Add the participant client's sub-commands to the argparse sub-parsers action ``sub``."""
    s = sub.add_parser("submit", help="upload a recovered field over HTTP")
    _common(s)
    s.add_argument("--case", required=True)
    s.add_argument("--method", required=True)
    s.add_argument("--field", required=True)
    s.add_argument("--convention", default="inverse", choices=["inverse", "forward"])
    s.add_argument("--frame", default="lps", choices=["lps", "ras"])
    s.add_argument("--units", default="mm", choices=["mm", "voxel"])
    s.add_argument("--runtime-s", type=float, default=None)
    s.add_argument("--wait", action="store_true", help="poll until scored or failed")
    s.set_defaults(func=_client)

    s = sub.add_parser("run-reference", help="run a reference registration method and submit it")
    _common(s)
    s.add_argument("method")
    s.add_argument("--suite", default=None)
    s.add_argument("--case", default=None)
    s.set_defaults(func=_client)
