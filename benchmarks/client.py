"""Participant client over the public HTTP API (``physreg submit`` / ``physreg run-reference``).

    physreg submit --case pelvis-quick-c00-exp1 --method my-demons --field disp.nii.gz --wait
    physreg run-reference demons --suite pelvis-quick --params '{"iterations": 80}'

The only way benchmarks/ talks to the service. Case images are downloaded once into a cache
(``$PHYSREG_CACHE`` or ``~/.cache/physreg``) keyed by server, case and a fingerprint of the
case record, so that a rebuilt case with the same id is downloaded again. Server errors are
raised as :class:`SubmitError` carrying the server's JSON code, message and hint.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import httpx

log = logging.getLogger(__name__)

FINAL = ("scored", "failed", "superseded")
SCORED = ("scored", "superseded")  # superseded: scored, and a newer scored upload of the method is on the board
DEFAULT_URL = "http://127.0.0.1:8000"
IMAGES = ("reference.nii.gz", "deformed.nii.gz")


class SubmitError(RuntimeError):
    def __init__(self, status: int, code: str, message: str, hint: str = ""):
        super().__init__(f"HTTP {status} {code}: {message}" + (f" (hint: {hint})" if hint else ""))
        self.status, self.code, self.message, self.hint = status, code, message, hint


def default_cache() -> Path:
    """Folder for downloaded cases: ``$PHYSREG_CACHE`` or ``~/.cache/physreg``."""
    return Path(os.environ.get("PHYSREG_CACHE") or Path.home() / ".cache" / "physreg")


class _ProgressReader:
    """A file wrapper that advances a tqdm bar as httpx reads the upload body."""

    def __init__(self, fh, bar):
        self.fh, self.bar = fh, bar

    def read(self, n: int = -1) -> bytes:
        """Read up to ``n`` bytes and advance the progress bar."""
        b = self.fh.read(n)
        self.bar.update(len(b))
        return b

    def __getattr__(self, name):
        return getattr(self.fh, name)


def _bar(total: int | None, desc: str, progress: bool):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="B", unit_scale=True, unit_divisor=1024, disable=not progress,
                leave=False)


@dataclass
class Client:
    url: str = DEFAULT_URL
    token: str | None = None
    timeout_s: float = 120.0
    progress: bool = False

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

    def get(self, path: str, **params) -> dict | list:
        """GET an API path with query parameters; the decoded JSON, or SubmitError."""
        with self._http() as http:
            return self._check(http.get(path, params=params or None))

    # -- reading ------------------------------------------------------------
    def suite(self, name: str) -> dict:
        """``GET /api/v1/suites/{name}``: the suite and its cases."""
        return self.get(f"/api/v1/suites/{name}")

    def case(self, case_id: str) -> dict:
        """One case's public record."""
        return self.get(f"/api/v1/cases/{case_id}")

    def leaderboard(self, suite: str, **params) -> dict:
        """The leaderboard of a suite (query parameters as the API takes them)."""
        return self.get("/api/v1/leaderboard", suite=suite, **params)

    def download_case(self, case_id: str, cache: Path | None = None, names=IMAGES) -> dict[str, Path]:
        """Public files of a case, from the cache when the case record is unchanged."""
        case = self.case(case_id)
        stamp = json.dumps({k: case.get(k) for k in ("grid", "magnitude_mm", "solver_version", "load_scale",
                                                     "truth_self_score")}, sort_keys=True)
        server = urlsplit(self.url).netloc.replace(":", "_") or "local"
        folder = (cache or default_cache()) / server / case_id / hashlib.sha1(stamp.encode()).hexdigest()[:12]
        folder.mkdir(parents=True, exist_ok=True)
        out = {}
        for name in names:
            path = folder / name
            if not path.exists():
                if name not in case["files"]:
                    raise SubmitError(404, "unknown_file", f"case {case_id} serves no {name}",
                                      "available: " + ", ".join(case["files"]))
                self._download(case["files"][name], path)
            out[name] = path
        return out

    def _download(self, href: str, path: Path) -> None:
        tmp = path.with_suffix(path.suffix + ".part")
        with self._http() as http, http.stream("GET", href) as r:
            if r.status_code >= 400:
                r.read()
                self._check(r)
            total = int(r.headers.get("content-length") or 0) or None
            with open(tmp, "wb") as fh, _bar(total, f"download {path.name}", self.progress) as bar:
                for chunk in r.iter_bytes(1 << 16):
                    fh.write(chunk)
                    bar.update(len(chunk))
        tmp.replace(path)

    # -- writing ------------------------------------------------------------
    def create_method(self, name: str, description: str = "", parameters: dict | None = None,
                      version: str = "") -> dict:
        """Create the method with its parameters; if the team has it already, check they agree."""
        body = {"name": name, "description": description, "parameters": parameters or {}, "version": version}
        with self._http() as http:
            r = http.post("/api/v1/methods", json=body)
        if r.status_code != 409:
            return self._check(r)
        same = [m for m in self.get("/api/v1/methods") if m["name"] == name and m["parameters"] == (parameters or {})]
        if not same:
            raise SubmitError(409, "method_exists", f"method {name!r} exists with other parameters",
                              "pass --name to submit these parameters as another method")
        return same[0]

    def submit(self, case_id: str, method: str, field: str | os.PathLike, convention: str = "inverse",
               frame: str = "lps", units: str = "mm", runtime_s: float | None = None) -> dict:
        """Upload a field (progress bar when ``progress``); returns the 202/200 body."""
        path = Path(field)
        data = {"method": method, "convention": convention, "frame": frame, "units": units}
        if runtime_s is not None:
            data["runtime_s"] = str(runtime_s)
        with self._http() as http, open(path, "rb") as fh, \
                _bar(path.stat().st_size, f"upload {case_id}", self.progress) as bar:
            r = http.post(f"/api/v1/cases/{case_id}/submissions", data=data,
                          files={"field": (path.name, _ProgressReader(fh, bar) if self.progress else fh,
                                           "application/octet-stream")})
        return self._check(r)

    def validate(self, case_id: str, field: str | os.PathLike, convention: str = "inverse", frame: str = "lps",
                 units: str = "mm") -> dict:
        """``POST /api/v1/validate``: a dry run on a public case (nothing stored, no quota); the report."""
        path = Path(field)
        data = {"case": case_id, "convention": convention, "frame": frame, "units": units}
        with self._http() as http, open(path, "rb") as fh, \
                _bar(path.stat().st_size, f"upload {path.name}", self.progress) as bar:
            r = http.post("/api/v1/validate", data=data,
                          files={"field": (path.name, _ProgressReader(fh, bar) if self.progress else fh,
                                           "application/octet-stream")})
        return self._check(r)

    def page_url(self, submission_id: int) -> str:
        """The submission's page on the site (status, scores, warnings)."""
        return f"{self.url.rstrip('/')}/submissions/{submission_id}"

    def submission(self, submission_id: int) -> dict:
        """One submission with its status and scores."""
        return self.get(f"/api/v1/submissions/{submission_id}")

    def wait(self, submission_id: int, timeout_s: float = 600.0, interval_s: float = 0.5) -> dict:
        """Poll until the submission is scored, failed or superseded (a newer one of its method took its place)."""
        t_end = time.monotonic() + timeout_s
        while True:
            body = self.submission(submission_id)
            if body["status"] in FINAL:
                return body
            if time.monotonic() > t_end:
                raise TimeoutError(f"submission {submission_id} still {body['status']} after {timeout_s} s")
            time.sleep(interval_s)


def warning_lines(body: dict) -> list[str]:
    """A submission's warnings in plain words."""
    out = []
    for w in body.get("warnings") or []:
        out.append(w.get("message", json.dumps(w)) if isinstance(w, dict) else str(w))
    return out


def format_validation(report: dict, regions=("prostate", "domain")) -> list[str]:
    """A dry run's report in plain words: grid, declaration, what it would score, the warnings."""
    d, g, dec = report["diagnostics"], report["grid"], report["declared"]
    grid = "the case grid" if g["match"] == "exact" else "half resolution (upsampled trilinearly, as when scored)"
    lines = [f"{report['case_id']}: {report['format']} field on {grid}, read as convention={dec['convention']} "
             f"frame={dec['frame']} units={dec['units']} (dry run: nothing stored, no quota used)",
             f"  mean eps over the {d['n_voxels']} voxels that move more than 0.5 mm: "
             f"{d['declared_eps_abs_mean']:.3f} mm as declared, {d['zero_field_eps_abs_mean']:.3f} mm for the zero field"]
    for r in sorted(d["readings"], key=lambda r: r["eps_abs_mean"]):
        lines.append(f"    read as {r['reading']:<26} {r['eps_abs_mean']:.3f} mm")
    lines.append("  it would score:")
    lines += format_scores({"id": "-", "status": "", "scores": report["would_score"]}, regions)[1:]
    lines += [f"  warning: {w}" for w in warning_lines(report)]
    if report["ok"]:
        lines.append("  no warning: the declaration reads this field best")
    return lines


def format_scores(body: dict, regions=("prostate", "domain")) -> list[str]:
    """Lines ``region eps_abs mean/p95, eps_rel, folding`` of a scored submission, then its warnings."""
    lines = [f"submission {body['id']} {body.get('case_id', '')} {body.get('method', '')}: {body['status']}"
             + (f" ({body['error']})" if body.get("error") else "")]
    scores = body.get("scores") or {}
    for region in [r for r in regions if r in scores] + [r for r in scores if r not in regions]:
        m = scores[region]
        e = m.get("eps_abs", {})
        if e.get("mean") is None:
            continue
        rel = (m.get("eps_rel") or {}).get("mean")
        fold = (m.get("fold_fraction") or {}).get("mean")
        lines.append(f"  {region:<14} eps_abs mean {e['mean']:.3f} mm  p95 {e['p95']:.3f} mm"
                     + (f"  eps_rel {rel:.3f}" if rel is not None else "")
                     + (f"  folding {100 * fold:.2f}%" if fold is not None else ""))
    if body.get("scores_hidden"):
        lines.append("  scores hidden (hidden suite, not released)")
    lines += [f"  warning: {w}" for w in warning_lines(body)]
    return lines

