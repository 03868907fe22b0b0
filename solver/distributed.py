"""Distributed precompute: the build queue, its task and ``physreg build-worker`` (the coordinator of
``physreg build-suite NAME --distributed`` is solver.build_coordinator).

The coordinator (``build-suite --distributed``) publishes one Celery task per case that is not
built yet to the queue ``PHYSREG_BUILD_QUEUE`` (default ``physreg-build``, apart from the service's
scoring queue) on the broker ``PHYSREG_BROKER_URL``; any number of ``physreg build-worker``
processes, on any machine that mounts the same data dir, consume them. A task carries the suite's
name and spec, the case id and the output folder, never a scene or a seed: the worker derives
the scene from the suite (as the local build does), and the hidden split's secret from the file
``<out>/<name>-test/.build-secret`` (mode 0600) that the coordinator writes for the duration of the
build, so the secret never travels through the broker.

Atomicity and registration. A worker writes its bundle to ``<suite>/<case_id>.h5.staged``
(solver.bundle.write_bundle: a temporary name, then a rename), a name that neither the service's
scan (``*.h5``) nor a manifest ever picks up. The coordinator takes the cases in suite order,
opens each staged bundle, checks its case id and reads its truth field; a case whose field
correlates above ``suites.MAX_CORRELATION`` with an earlier one is built again, by a worker, with
the earlier cases to compare against (``suites.simulate_independent``), so the cases and their
``stats["independence"]`` are those the local build ships. Only after every case is in does the
coordinator rename the staged bundles to ``<case_id>.h5``, re-open each, and write the suite's
``manifest.json`` (atomically, once). A failed case leaves no manifest.

Delivery: ``acks_late`` + ``reject_on_worker_lost`` and prefetch 1. A killed pool child's task is
requeued at once; a killed worker's task stays unacknowledged and Redis hands it to another
worker after the visibility timeout (``PHYSREG_BUILD_VISIBILITY_TIMEOUT_S``, default 4 h: longer
than the slowest case, or a case would be built twice, harmlessly). A duplicate delivery writes
the same staged bundle again.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import socket
import tempfile
import time
import uuid
from pathlib import Path

from celery import Celery

log = logging.getLogger(__name__)

TASK_NAME = "physreg.build_case"
DEFAULT_QUEUE = "physreg-build"
SECRET_FILE = ".build-secret"
MANIFEST = "manifest.json"
STALE_TMP_S = 60.0  # a write_bundle temp file untouched this long belongs to a writer that died


class BrokerMissingError(RuntimeError):
    """``--distributed`` without ``PHYSREG_BROKER_URL``."""


def queue_name() -> str:
    """The build queue (``PHYSREG_BUILD_QUEUE``)."""
    return os.environ.get("PHYSREG_BUILD_QUEUE") or DEFAULT_QUEUE


def settings() -> dict:
    """Celery settings of the build queue, from the environment (broker, queue, key prefix, visibility timeout)."""
    url = os.environ.get("PHYSREG_BROKER_URL")
    if not url:
        raise BrokerMissingError("--distributed needs a broker: set PHYSREG_BROKER_URL (e.g. redis://host:6379/0)")
    prefix = os.environ.get("PHYSREG_CELERY_KEY_PREFIX", "")
    vt = float(os.environ.get("PHYSREG_BUILD_VISIBILITY_TIMEOUT_S") or 4 * 3600)
    restore = float(os.environ.get("PHYSREG_CELERY_RESTORE_INTERVAL_S") or 10)
    return dict(
        broker_url=url, result_backend=url, broker_connection_retry_on_startup=True,
        broker_transport_options={"visibility_timeout": vt, "global_keyprefix": prefix,
                                  "unacked_restore_interval": restore},
        result_backend_transport_options={"global_keyprefix": prefix}, result_expires=7 * 86400,
        task_default_queue=queue_name(), task_acks_late=True, task_reject_on_worker_lost=True,
        task_serializer="json", result_serializer="json", accept_content=["json"],
        worker_prefetch_multiplier=1, worker_hijack_root_logger=False,
        worker_cancel_long_running_tasks_on_connection_loss=True)


def configure() -> Celery:
    """The worker's app (it holds the task) configured from the environment."""
    app.conf.update(settings())
    return app


def client_app() -> Celery:
    """A fresh app for one coordinator run: its connections follow the environment of now (an app caches
    its broker and backend connections, so reconfiguring one in place would publish with the old ones)."""
    client = Celery("physreg-build-client", set_as_current=False)
    client.conf.update(settings())
    return client


app = Celery("physreg-build", set_as_current=False)


def spec_to_json(spec) -> dict:
    """A ``suites.SuiteSpec`` as JSON (sent with each task, so workers build the coordinator's suite)."""
    return {"grid": spec.grid.model_dump(mode="json"), "mesh": spec.mesh.model_dump(mode="json"),
            "n_train": spec.n_train, "n_test": spec.n_test, "ladder": list(spec.ladder)}


def register_spec(name: str, spec_json: dict) -> None:
    """Make the coordinator's suite known here; refuse one that this worker defines otherwise."""
    from . import suites
    from .scene import GridSpec, MeshSettings

    spec = suites.SuiteSpec(grid=GridSpec(**spec_json["grid"]), mesh=MeshSettings(**spec_json["mesh"]),
                            n_train=spec_json["n_train"], n_test=spec_json["n_test"], ladder=tuple(spec_json["ladder"]))
    known = suites.SUITES.setdefault(name, spec)
    if spec_to_json(known) != spec_to_json(spec):
        raise ValueError(f"suite {name!r} differs between the coordinator and this worker (another code version?)")


def staged_path(final: Path) -> Path:
    """Where a worker writes the bundle that the coordinator renames to ``final`` once verified."""
    return final.with_name(final.name + ".staged")


def read_secret(out_dir: Path, name: str) -> str:
    """The hidden split's secret that the coordinator left for the workers of the running build."""
    return (out_dir / f"{name}-test" / SECRET_FILE).read_text().strip()


def write_secret(out_dir: Path, name: str, secret: str) -> Path:
    """Leave the hidden split's secret for the workers: ``<out>/<name>-test/.build-secret``, mode 0600."""
    d = out_dir / f"{name}-test"
    d.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".secret-")  # 0600
    with os.fdopen(fd, "w") as f:
        f.write(secret)
    os.replace(tmp, d / SECRET_FILE)
    return d / SECRET_FILE


def truth_of(path: Path, case_id: str):
    """(forward, valid) of a bundle, after checking that it opens and is case ``case_id``."""
    from .bundle import BundleError, BundleReader

    with BundleReader(path) as b:
        if b.case_id != case_id:
            raise BundleError(f"{path.name} holds case {b.case_id!r}, expected {case_id!r}")
        return b.array("truth/forward"), b.array("truth/valid").astype(bool)


def build_case_job(job: dict) -> dict:
    """Build one case of a task: writes ``<out>/<suite>/<case_id>.h5.staged``; returns a JSON status dict."""
    from . import suites
    from .hyperelastic import FoldedFieldError
    from .newton import NewtonError
    from .pipeline import bundle_path

    t0 = time.perf_counter()
    who = {"host": socket.gethostname(), "pid": os.getpid()}
    name, split, cid = job["name"], job["split"], job["case_id"]
    register_spec(name, job["spec"])
    out_dir = Path(job["out"]) if job.get("out") else suites.default_out_dir()
    secret = read_secret(out_dir, name) if split == "test" else None
    sc = next(s for s in suites.split_scenes(name, split, secret) if s.case_id == cid)
    log.info("building case %s (attempt on %s pid %d)", cid, who["host"], who["pid"])
    accepted = {}
    for other in job.get("compare_with") or []:
        final = out_dir / other["suite"] / f"{other['case_id']}.h5"
        src = staged_path(final) if staged_path(final).exists() else final
        accepted[other["case_id"]] = truth_of(src, other["case_id"])
    try:
        path = suites.build_one(sc, out_dir, secret, accepted, path=staged_path(bundle_path(out_dir, sc)),
                                known_unsolvable=job.get("known_unsolvable") or (),
                                known_out_of_range=job.get("known_out_of_range") or (),
                                known_correlated=job.get("known_correlated") or ())
    except (FoldedFieldError, NewtonError) as exc:
        status = "beyond_model" if suites.is_upper_ladder_rung(sc) else "failed"
        log.warning("case %s: %s (%s)", cid, status, type(exc).__name__)
        return {"status": status, "case_id": cid, "error": f"{type(exc).__name__}: {exc}", **who}
    except Exception as exc:  # reported to the coordinator, which lists it as failed
        log.exception("case %s failed", cid)
        return {"status": "failed", "case_id": cid, "error": f"{type(exc).__name__}: {exc}", **who}
    log.info("built case %s -> %s", cid, path.name)
    return {"status": "built", "case_id": cid, "time_s": time.perf_counter() - t0, **who}


@app.task(name=TASK_NAME)
def build_case_task(job: dict) -> dict:
    """Celery entry of :func:`build_case_job`."""
    return build_case_job(job)


def run_worker(concurrency: int = 1, hostname: str | None = None) -> int:
    """``physreg build-worker``: consume the build queue until SIGTERM/SIGINT (concurrency 1: solo pool)."""
    configure()
    argv = ["worker", f"--concurrency={concurrency}", f"--pool={'solo' if concurrency == 1 else 'prefork'}",
            "-Q", queue_name(), "--loglevel=INFO", "--without-gossip", "--without-mingle",
            f"--hostname={hostname or f'build-{os.getpid()}@{socket.gethostname()}'}"]
    log.info("starting build worker on queue %s (concurrency %d)", queue_name(), concurrency)
    try:
        app.worker_main(argv=argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(suite_dir: Path, suite: str, case_ids: list[str], left_out: list[str]) -> Path:
    """Write ``<suite_dir>/manifest.json`` atomically after re-opening every listed bundle."""
    cases = []
    for cid in sorted(case_ids):
        p = suite_dir / f"{cid}.h5"
        truth_of(p, cid)
        cases.append({"case_id": cid, "file": p.name, "bytes": p.stat().st_size, "sha256": _sha256(p)})
    body = {"suite": suite, "n_cases": len(cases), "cases": cases, "left_out": sorted(left_out),
            "written_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    fd, tmp = tempfile.mkstemp(dir=suite_dir, prefix=".manifest-", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(body, f, indent=1, sort_keys=True)
    os.chmod(tmp, 0o644)
    os.replace(tmp, suite_dir / MANIFEST)
    return suite_dir / MANIFEST


def sweep_temp(dirs, older_than_s: float = STALE_TMP_S) -> dict:
    """Remove write_bundle temp files (``*.h5.tmp``) untouched for ``older_than_s``; counts removed and left."""
    removed, left = 0, []
    now = time.time()
    for d in dirs:
        for p in Path(d).glob("*.h5.tmp") if Path(d).is_dir() else []:
            if now - p.stat().st_mtime >= older_than_s:
                p.unlink(missing_ok=True)
                removed += 1
            else:
                left.append(p.name)
    return {"removed": removed, "left": sorted(left)}

