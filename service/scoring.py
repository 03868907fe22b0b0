"""Scoring orchestration: one submission id in, Score rows out. The field math is solver.scoring's."""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from . import crud
from .blobs import data_store
from .config import Settings
from .db import writing
from .models import Submission, utcnow
from .observability import bind_submission_id

log = logging.getLogger(__name__)


class TruthCache:
    """The truth of the most recently scored cases, keyed by bundle path and mtime."""

    def __init__(self, size: int = 2):
        self.size = size
        self._items: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, path: str | Path):
        """The :class:`CaseTruth` of a bundle, read once per file version and kept (LRU)."""
        from solver.bundle import BundleReader
        from solver.scoring import CaseTruth

        path = Path(path)
        key = (str(path), path.stat().st_mtime_ns)
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        with BundleReader(path) as b:
            truth = CaseTruth.from_bundle(b)
        if self.size > 0:
            with self._lock:
                self._items[key] = truth
                while len(self._items) > self.size:
                    self._items.popitem(last=False)
        return truth


_default_cache: TruthCache | None = None
_generation = 0  # bumped whenever this process changes scores: in-process caches compare against it
_generation_lock = threading.Lock()


def scores_generation() -> int:
    """A counter bumped whenever scores change (the leaderboard cache keys on it)."""
    return _generation


def bump_generation() -> None:
    """Increment the scores generation, invalidating cached boards."""
    global _generation
    with _generation_lock:
        _generation += 1


def default_cache(settings: Settings) -> TruthCache:
    """The process-wide truth cache, rebuilt if its configured size changed."""
    global _default_cache
    if _default_cache is None or _default_cache.size != settings.truth_cache_size:
        _default_cache = TruthCache(settings.truth_cache_size)
    return _default_cache


def warm_kernels() -> float:
    """Compile or load the scorer's numba kernels (cached on disk after the first time) so that the first
    submission is not slow; a no-op with ``PHYSREG_KERNELS=numpy``. Returns the seconds it took."""
    from solver.fastscore import kernels_choice

    t0 = time.perf_counter()
    if kernels_choice() == "numba":
        from solver.kernels import warm

        warm()
    return time.perf_counter() - t0


def _diagnose(truth, field, path: Path, filename: str, declared, scores: dict) -> list:
    """Warnings from service.diagnostics (public cases only)."""
    from service.diagnostics import diagnose

    try:
        return list(diagnose(truth, field=field, declared=declared, path=path, filename=filename, scores=scores) or [])
    except Exception as exc:  # noqa: BLE001 - a diagnostic never fails a submission
        log.exception("diagnostics failed")
        return [{"code": "diagnostics_failed", "message": f"diagnostics could not run: {exc}"}]


@bind_submission_id
def process_submission(submission_id: int, session_factory: sessionmaker[Session], settings: Settings,
                       cache: TruthCache | None = None) -> None:
    """Score one submission. Idempotent: scored/failed submissions and live leases are left alone.

    Database errors propagate, leaving the row in ``scoring``; its lease then expires and it is
    requeued. A problem with the uploaded field (IngestError) fails the submission with its reason.
    Any other error (a bundle being rebuilt, memory, a bug) is retried: the lease is expired so the
    next sweep requeues it, until ``max_attempts``; the stored message names no server detail.
    """
    from solver.scoring import score_field

    from .ingest import Declared, IngestError, load_submission

    cache = cache or default_cache(settings)
    with writing(session_factory()) as session:
        if not crud.claim(session, submission_id, settings.lease_s, settings.max_attempts):
            log.info("submission %s not claimable (already done, leased elsewhere, or unknown)", submission_id)
            return
        sub = session.get(Submission, submission_id)
        store = data_store(settings)  # service.blobs: bundles and uploads through one interface
        job = _Job(attempts=sub.attempts, case_id=sub.case.case_id, bundle=str(store.local_path(sub.case.path)),
                   path=store.local_path(sub.file_path),
                   filename=sub.filename, convention=sub.convention, frame=sub.frame, units=sub.units,
                   public=sub.case.visibility == "public" and sub.case.suite.visibility == "public")
    # No transaction is open during the heavy part.
    t0 = time.perf_counter()
    try:
        truth = cache.get(job.bundle)
        declared = Declared(job.convention, job.frame, job.units)
        # float32 kept when no conversion is needed: the scorer reads it as is (no float64 copy).
        field = load_submission(job.path, job.filename, truth.grid, declared, keep_float32=True)
        scores = score_field(truth, field, job.convention)
        warnings = (_diagnose(truth, np.asarray(field, np.float64), job.path, job.filename, declared, scores)
                    if job.public else [])
        del field
    except Exception as exc:  # noqa: BLE001 - recorded on the submission, which stays visible
        if isinstance(exc, IngestError):
            with writing(session_factory()) as session:
                _finish(session, submission_id, "failed", error=f"{exc.code}: {exc.message}")
            return
        log.exception("scoring submission %s failed (attempt %d of %d)", submission_id, job.attempts,
                      settings.max_attempts)
        msg = f"internal error while scoring ({type(exc).__name__}); the details are in the service log"
        with writing(session_factory()) as session:
            if job.attempts < settings.max_attempts:
                sub = session.get(Submission, submission_id)
                sub.error = f"{msg}; attempt {job.attempts} of {settings.max_attempts}, will be retried"
                sub.lease_expires_at = utcnow()  # the next sweep requeues it
                session.commit()
            else:
                _finish(session, submission_id, "failed", error=msg)
        return
    with writing(session_factory()) as session:
        crud.write_scores(session, submission_id, scores)
        _finish(session, submission_id, "scored", warnings=warnings)
    bump_generation()
    log.info("scored submission %s (case %s) in %.2f s", submission_id, job.case_id, time.perf_counter() - t0)


@dataclass(frozen=True)
class _Job:
    attempts: int
    case_id: str
    bundle: str
    path: Path
    filename: str
    convention: str
    frame: str
    units: str
    public: bool


def _finish(session: Session, submission_id: int, status: str, error: str | None = None,
            warnings: list | None = None) -> None:
    sub = session.get(Submission, submission_id)
    sub.status, sub.error, sub.finished_at, sub.lease_expires_at = status, error, utcnow(), None
    if warnings is not None:
        sub.warnings = warnings
    session.commit()
