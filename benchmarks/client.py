"""Participant client over HTTP (``physreg submit``): the service's only way in for benchmarks/.

    physreg submit --case pelvis-quick-c00-exp1 --method my-demons --field disp.nii.gz --wait

The token comes from ``--token`` or ``$PHYSREG_TOKEN``. Server errors are shown as the
server's own JSON message and hint, and the command exits non-zero.
"""
from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

log = logging.getLogger(__name__)

FINAL = ("scored", "failed")


class SubmitError(RuntimeError):
    def __init__(self, status: int, code: str, message: str, hint: str = ""):
        super().__init__(f"HTTP {status} {code}: {message}" + (f" (hint: {hint})" if hint else ""))
        self.status, self.code, self.message, self.hint = status, code, message, hint


@dataclass
class Client:
    url: str = "http://127.0.0.1:8000"
    token: str | None = None
    timeout_s: float = 120.0

    def _http(self) -> httpx.Client:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        return httpx.Client(base_url=self.url.rstrip("/"), headers=headers, timeout=self.timeout_s)

    @staticmethod
    def _check(r: httpx.Response) -> dict:
        if r.status_code >= 400:
            try:
                err = r.json().get("error", {})
            except ValueError:
                err = {}
            raise SubmitError(r.status_code, err.get("code", "http_error"), err.get("message", r.text[:200]),
                              err.get("hint", ""))
        return r.json()

    def submit(self, case_id: str, method: str, field: str | os.PathLike, convention: str = "inverse",
               frame: str = "lps", units: str = "mm", runtime_s: float | None = None) -> dict:
        path = Path(field)
        data = {"method": method, "convention": convention, "frame": frame, "units": units}
        if runtime_s is not None:
            data["runtime_s"] = str(runtime_s)
        with self._http() as http, open(path, "rb") as fh:
            r = http.post(f"/api/v1/cases/{case_id}/submissions", data=data,
                          files={"field": (path.name, fh, "application/octet-stream")})
        return self._check(r)

    def submission(self, submission_id: int) -> dict:
        with self._http() as http:
            return self._check(http.get(f"/api/v1/submissions/{submission_id}"))

    def wait(self, submission_id: int, timeout_s: float = 600.0, interval_s: float = 0.5) -> dict:
        t_end = time.monotonic() + timeout_s
        while True:
            body = self.submission(submission_id)
            if body["status"] in FINAL:
                return body
            if time.monotonic() > t_end:
                raise TimeoutError(f"submission {submission_id} still {body['status']} after {timeout_s} s")
            time.sleep(interval_s)


def client_command(args) -> int:
    if args.command != "submit":
        print("physreg run-reference: the reference methods are not part of this release yet", file=sys.stderr)
        return 2
    token = args.token or os.environ.get("PHYSREG_TOKEN")
    if not token:
        print("physreg submit: no token; pass --token or set PHYSREG_TOKEN "
              "(physreg admin create-team NAME prints one)", file=sys.stderr)
        return 2
    client = Client(args.url, token)
    try:
        body = client.submit(args.case, args.method, args.field, args.convention, args.frame, args.units,
                             args.runtime_s)
        if args.wait:
            body = client.wait(body["id"])
    except (SubmitError, TimeoutError, httpx.HTTPError, OSError) as exc:
        print(f"physreg submit: {exc}", file=sys.stderr)
        return 1
    if args.json:
        sys.stdout.write(json.dumps(body, sort_keys=True) + "\n")
    else:
        print(f"submission {body['id']}: {body['status']}")
        for region, metrics in (body.get("scores") or {}).items():
            e = metrics.get("eps_abs", {})
            if e.get("mean") is not None:
                print(f"  {region:<12} eps_abs mean {e['mean']:.3f} mm  p95 {e['p95']:.3f} mm")
    return 1 if body.get("status") == "failed" else 0
