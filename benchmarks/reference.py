"""Run a reference method on a suite's cases and submit each field over HTTP (``run-reference``).

Only the public API: the images come from the case's download links, the field goes up as a
``.mha`` (SimpleITK vector image, inverse convention), the method is created with its
parameters so the board shows them, and each submission is polled until scored.
"""
from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

from .client import Client, format_scores


class ReferenceRunError(RuntimeError):
    pass


def method_name(method: str, params: dict, defaults: dict) -> str:
    """``METHOD`` for the default parameters, else ``METHOD-<8 hex of the parameters>``."""
    if params == defaults:
        return method
    return f"{method}-{hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:8]}"


def run_reference(client: Client, method: str, params: dict | None = None, suite: str | None = None,
                  cases: list[str] | None = None, name: str | None = None, cache: Path | None = None,
                  wait: bool = True, timeout_s: float = 900.0, echo=None) -> dict:
    """Register every case (moving = reference, fixed = deformed), submit, wait.

    Returns ``{"method", "name", "params", "submissions": [submission bodies], "errors": [...]}``.
    A case whose registration raises is recorded in ``errors`` and the rest still run.
    """
    import SimpleITK as sitk

    from . import methods
    try:
        spec = methods.get(method)
        p = methods.parse_params(method, params or {})
    except (KeyError, ValueError) as exc:
        raise ReferenceRunError(str(exc)) from exc
    pdict = p.model_dump(mode="json")
    name = name or method_name(method, pdict, spec.params().model_dump(mode="json"))
    client.create_method(name, description=spec.description, parameters={"method": method, **pdict})
    case_ids = cases or [c["case_id"] for c in client.suite(suite)["cases"]]
    out = {"method": method, "name": name, "params": pdict, "submissions": [], "errors": []}
    with tempfile.TemporaryDirectory(prefix="physreg-field-") as tmp:
        for cid in case_ids:
            files = client.download_case(cid, cache)
            ref = sitk.ReadImage(str(files["reference.nii.gz"]), sitk.sitkFloat32)
            dfm = sitk.ReadImage(str(files["deformed.nii.gz"]), sitk.sitkFloat32)
            try:
                res = methods.run(method, ref, dfm, p)
            except Exception as exc:  # a method failure is a result, not a crash
                out["errors"].append({"case_id": cid, "error": f"{type(exc).__name__}: {exc}"})
                if echo:
                    echo(f"{cid}: {method} failed: {type(exc).__name__}: {exc}")
                continue
            path = Path(tmp) / f"{cid}.mha"
            sitk.WriteImage(sitk.Cast(res.field, sitk.sitkVectorFloat32), str(path), True)
            body = client.submit(cid, name, path, runtime_s=round(res.runtime_s, 3))
            if wait:
                body = client.wait(body["id"], timeout_s=timeout_s)
            body["runtime_s_measured"] = res.runtime_s
            out["submissions"].append(body)
            if echo:
                echo("\n".join(format_scores(body)) if "scores" in body else f"{cid}: submission {body['id']} "
                     f"{body['status']}")
    return out
