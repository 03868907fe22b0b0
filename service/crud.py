"""Database operations used by the API, the workers and the admin commands.

One module (just over 300 lines) on purpose, as the template's ``crud.py``: it holds the writes and
the shared look-ups of every table, so the claim, requeue and score-write rules (and their locks)
sit side by side; its functions are small and grouped by table (teams and tokens, methods, suites
and cases, submissions and their scores).
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
from sqlalchemy import delete, func, insert, or_, select, update
from sqlalchemy.orm import Session

from . import dedupe, names
from .heartbeat import scorer_id
from .ingest import IngestError
from .models import Case, LatestScore, Method, Score, Submission, Suite, Team, utcnow

log = logging.getLogger(__name__)

TOKEN_PREFIX = "prb"


# -- teams and tokens ----------------------------------------------------------
def hash_secret(secret: str) -> str:
    """SHA-256 hex digest of a token, as stored."""
    return hashlib.sha256(secret.encode()).hexdigest()


def create_team(session: Session, name: str) -> tuple[Team, str]:
    """Create a team; the returned token is shown once and only its hash is stored.

    Raises IngestError 422 for an invalid name (service.names) and 409 if the team exists.
    """
    names.check_team_name(name)
    if session.scalar(select(Team.id).where(Team.name == name)) is not None:
        raise IngestError("team_exists", f"team {name!r} exists", "pick another name")
    key_id, secret = secrets.token_hex(8), secrets.token_urlsafe(32)
    team = Team(name=name, key_id=key_id, token_hash=hash_secret(secret))
    session.add(team)
    session.flush()
    return team, f"{TOKEN_PREFIX}_{key_id}_{secret}"


def authenticate(session: Session, token: str) -> Team | None:
    """Look the team up by the public key id, then compare the secret's hash in constant time."""
    parts = token.split("_", 2)
    if len(parts) != 3 or parts[0] != TOKEN_PREFIX:
        return None
    team = session.scalar(select(Team).where(Team.key_id == parts[1]))
    expected = team.token_hash if team is not None else hash_secret("")
    ok = hmac.compare_digest(hash_secret(parts[2]), expected)
    return team if ok and team is not None else None


# -- methods -------------------------------------------------------------------
def get_method(session: Session, team: Team, name: str) -> Method | None:
    """The team's method of that name; None for a name no method can have (never queried: a NUL
    byte in a query fails on PostgreSQL)."""
    if names.method_name_problem(name):
        return None
    return session.scalar(select(Method).where(Method.team_id == team.id, Method.name == name))


def create_method(session: Session, team: Team, name: str, **fields) -> Method:
    """A new method; IngestError 422 ``bad_method_name`` for a name service.names refuses."""
    names.check_method_name(name)
    m = Method(team_id=team.id, name=name, **fields)
    session.add(m)
    session.flush()
    return m


def get_or_create_method(session: Session, team: Team, name: str) -> Method:
    """The team's method of this name, created if absent."""
    return get_method(session, team, name) or create_method(session, team, name)


# -- suites and cases ------------------------------------------------------------
def get_case(session: Session, case_id: str) -> Case | None:
    """The case with this case id, or None."""
    return session.scalar(select(Case).where(Case.case_id == case_id))


def get_suite(session: Session, name: str) -> Suite | None:
    """The suite with this name, or None."""
    return session.scalar(select(Suite).where(Suite.name == name))


def set_release(session: Session, suite: Suite, released: bool) -> Suite:
    """Release (or hide) a hidden suite's per-case scores: a generation change every cache keys on.

    The caller commits. Every process's cached responses about the suite are refused from then on,
    whatever their age, because each serve compares the generation stored with them to this one.
    """
    suite.released = released  # models._visibility_changed bumps suite.generation if this changes it
    session.flush()
    return suite


def suite_generation(session: Session, name: str) -> int | None:
    """The suite's visibility generation (None: no such suite). One indexed read per served response."""
    return session.scalar(select(Suite.generation).where(Suite.name == name))


def largest_case_voxels(session: Session) -> int | None:
    """Voxel count of the largest registered case, or None with no case."""
    return session.scalar(select(func.max(Case.n_voxels)))


def _case_metadata(path: Path) -> dict:
    from solver.bundle import BundleReader
    from solver.fields import norm
    from solver.scoring import CaseTruth, truth_self_score

    with BundleReader(path) as b:
        scene, stats, grid, labels = b.scene, b.stats, b.grid, b.labels_table
        load = scene.get("load") or {}
        valid = b.array("truth/valid").astype(bool)
        magnitude = float(norm(b.array("truth/forward").astype(np.float64))[valid].max()) if valid.any() else 0.0
        if "truth_self_score" not in stats:
            log.info("%s has no truth_self_score in stats; computing it", path.name)
            stats = dict(stats, truth_self_score=truth_self_score(CaseTruth.from_bundle(b)))
        return dict(
            case_id=b.case_id, suite=scene.get("suite") or b.suite, grid=grid.to_dict(), n_voxels=grid.n_voxels,
            organs=[n for k, n in sorted(labels.items()) if k != 0], load_kind=str(load.get("kind", "")),
            load_scale=float(load["scale"]) if load.get("scale") is not None else None, magnitude_mm=magnitude,
            split=str(scene.get("split", "test")), visibility=str(scene.get("visibility", "public")),
            stats=stats, solver_version=b.solver_version,
        )


def register_bundle(session: Session, path: str | Path) -> Case:
    """Register (or refresh) one case bundle. Idempotent: the case_id is the key."""
    path = Path(path).resolve()
    meta = _case_metadata(path)
    suite_name = meta.pop("suite")
    suite = get_suite(session, suite_name)
    if suite is None:
        suite = Suite(name=suite_name)
        session.add(suite)
        session.flush()
    case = get_case(session, meta["case_id"])
    if case is None:
        case = Case(suite_id=suite.id, path=str(path), **meta)
        session.add(case)
    else:
        if case.suite_id != suite.id:
            raise ValueError(f"case {case.case_id} is already registered in another suite")
        case.path = str(path)
        for k, v in meta.items():
            setattr(case, k, v)
    if meta["visibility"] == "hidden":
        suite.visibility = "hidden"  # a change bumps suite.generation: cached public views of it are wrong now
    session.flush()
    return case


def bundle_paths(root: str | Path) -> list[Path]:
    """The ``.h5`` bundles under a folder (sorted), or the file itself."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*.h5") if p.is_file())


# -- submissions -----------------------------------------------------------------
def find_duplicate(session: Session, method_id: int, case_pk: int, sha256: str, declared=None) -> Submission | None:
    """The submission this upload repeats: same file (sha256) and declaration, not superseded (service.dedupe)."""
    return dedupe.find_duplicate(session, method_id, case_pk, sha256, declared)


def reserve_hidden_slot(session: Session, method: Method, case: Case, sha256: str, declared=None) -> None:
    """On a hidden, unreleased suite each method gets one scored submission per case.

    Call it in the transaction that inserts the submission, before the insert: it locks the
    method's row (PostgreSQL row lock; on SQLite the write lock), so two concurrent uploads of one
    method to one case cannot both pass. A failed submission (refused field) does not use the slot.
    Raises IngestError 409 ``hidden_resubmission``. README "Hidden-suite policy" says why.
    """
    # The write comes first, before any read: on SQLite a deferred transaction that reads and then
    # writes fails at once if another connection wrote in between (SQLITE_BUSY_SNAPSHOT).
    session.execute(update(Method).where(Method.id == method.id).values(name=Method.name)
                    .execution_options(synchronize_session=False))
    suite = session.get(Suite, case.suite_id)
    if suite.per_case_scores_visible:
        return
    taken = session.scalar(select(Submission).where(
        Submission.method_id == method.id, Submission.case_id == case.id, Submission.status != "failed").limit(1))
    if taken is not None and (dedupe.file_sha256(session, taken) != sha256
                              or (declared is not None and not dedupe.same_declaration(taken, declared))):
        raise IngestError("hidden_resubmission",
                          f"method {method.name!r} already has a submission for hidden case {case.case_id}",
                          "a hidden suite scores one submission per method and case (the same file with another "
                          "convention, frame or units is another submission): upload a new version "
                          "under a new method name (it starts over on every case and counts against the "
                          "daily limits)")


def submissions_today(session: Session, method_id: int, suite_id: int, now: datetime | None = None) -> int:
    """Submissions of a method to a suite since 00:00 UTC today."""
    now = now or utcnow()
    day = now.replace(hour=0, minute=0, second=0, microsecond=0)
    return session.scalar(
        select(func.count(Submission.id)).join(Case, Case.id == Submission.case_id)
        .where(Submission.method_id == method_id, Case.suite_id == suite_id, Submission.created_at >= day)) or 0


def team_submissions_today(session: Session, team_id: int, suite_id: int, now: datetime | None = None) -> int:
    """All of a team's submissions to a suite today, over every method it has (new names included)."""
    now = now or utcnow()
    day = now.replace(hour=0, minute=0, second=0, microsecond=0)
    return session.scalar(
        select(func.count(Submission.id)).join(Case, Case.id == Submission.case_id)
        .join(Method, Method.id == Submission.method_id)
        .where(Method.team_id == team_id, Case.suite_id == suite_id, Submission.created_at >= day)) or 0


def claim(session: Session, submission_id: int, lease_s: float, max_attempts: int) -> bool:
    """queued → scoring (or take over an expired lease), attempts + 1. True if this caller owns it now."""
    now = utcnow()
    res = session.execute(
        update(Submission)
        .where(Submission.id == submission_id, Submission.attempts < max_attempts,
               or_(Submission.status == "queued",
                   (Submission.status == "scoring") & (Submission.lease_expires_at < now)))
        .values(status="scoring", attempts=Submission.attempts + 1, started_at=now,
                lease_expires_at=now + timedelta(seconds=lease_s), error=None,
                scorer=scorer_id(), heartbeat_at=now)
        .execution_options(synchronize_session=False))
    session.commit()
    return res.rowcount == 1


def requeue_stale(session: Session, max_attempts: int) -> list[int]:
    """Submissions whose lease ran out go back to queued (or fail after max_attempts).

    Returns every id now queued, oldest first, so a starting worker can pick them all up.
    """
    now = utcnow()
    stale = (Submission.status == "scoring") & (Submission.lease_expires_at < now)
    session.execute(update(Submission).where(stale, Submission.attempts >= max_attempts)
                    .values(status="failed", finished_at=now, lease_expires_at=None,
                            error=f"gave up after {max_attempts} attempts (worker lost each time)")
                    .execution_options(synchronize_session=False))
    n = session.execute(update(Submission).where(stale).values(status="queued", lease_expires_at=None)
                        .execution_options(synchronize_session=False)).rowcount
    session.commit()
    if n:
        log.warning("requeued %d submission(s) whose scoring lease expired", n)
    return list(session.scalars(select(Submission.id).where(Submission.status == "queued").order_by(Submission.id)))


STAT_NAMES = ("mean", "std", "median", "p95", "max")


def write_scores(session: Session, submission_id: int, scores: dict, metric_version: int | None = None) -> int:
    """Replace the Score rows of a submission with ``{region: {metric: {stat: value}}}``.

    Every row records ``metric_version`` (default: this code's ``solver.scoring.METRIC_VERSION``,
    the version that computed ``scores`` in this process).

    Also keeps ``latest_scores``: if this is its method's latest scored submission for the case
    (highest id), its rows replace that (method, case)'s rows there. The method's row is locked
    first, so concurrent scorers of one method serialise here. Returns the number of Score rows.
    """
    from solver.scoring import METRIC_VERSION

    version = METRIC_VERSION if metric_version is None else int(metric_version)
    sub = session.get(Submission, submission_id)
    session.execute(select(Method.id).where(Method.id == sub.method_id).with_for_update())
    session.execute(delete(Score).where(Score.submission_id == submission_id))
    rows = [dict(region=region, metric=metric, **{k: _finite(stats.get(k)) for k in STAT_NAMES})
            for region, metrics in scores.items() for metric, stats in metrics.items() if metric != "n_voxels"]
    # One executemany per table, not one ORM object per row: at pelvis-quick size the store was half the
    # time of a submission (benchmarks/scoring_speed.py).
    if rows:
        session.execute(insert(Score), [dict(submission_id=submission_id, metric_version=version, **r) for r in rows])
    where = (LatestScore.method_id == sub.method_id, LatestScore.case_id == sub.case_id)
    current = session.scalar(select(func.max(LatestScore.submission_id)).where(*where))
    if current is None or current <= submission_id:
        session.execute(delete(LatestScore).where(*where))
        if rows:
            session.execute(insert(LatestScore), [dict(method_id=sub.method_id, case_id=sub.case_id,
                                                       submission_id=submission_id, **r) for r in rows])
    session.flush()
    return len(rows)


def _finite(v):
    if v is None:
        return None
    v = float(v)
    return v if np.isfinite(v) else None


def scores_metric_version(session: Session, submission_id: int) -> int | None:
    """The oldest ``metric_version`` among a submission's score rows (None when it has none)."""
    return session.scalar(select(func.min(Score.metric_version)).where(Score.submission_id == submission_id))


def scores_of(session: Session, submission_id: int) -> dict:
    """Scores of a submission as ``{region: {metric: {stat: value}}}``."""
    out: dict = {}
    for s in session.scalars(select(Score).where(Score.submission_id == submission_id)):
        out.setdefault(s.region, {})[s.metric] = {k: getattr(s, k) for k in ("mean", "std", "median", "p95", "max")
                                                  if getattr(s, k) is not None}
    return out
