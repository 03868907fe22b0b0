"""Which upload is a duplicate, and which submission is superseded (README "Re-uploads").

The duplicate key is (method, case, file sha256, declaration): the same file uploaded again with
another ``convention``/``frame``/``units`` is a new submission, and once it is scored the older
one is *superseded*: the board (``latest_scores``, the latest scored submission per method and
case) shows the newer one, and the older one's status says so. A re-upload of a superseded
submission's file and declaration is new too (it puts that reading back on the board).

Storage: the schema keeps one row per (method, case, ``sha256``) (unique constraint
``uq_submissions_method_case_sha``). So the first row of a file stores the file's sha256, and every
later row of the same file (another declaration, or a re-upload) stores a derived key,
sha256("<file sha256>:<n>") for the first free n = 1, 2, ...; :func:`file_sha256` derives the
file's hash back at query time from the sibling rows. (A migration widening the constraint to
the declaration would make the derived keys unnecessary.)
"""
from __future__ import annotations

import hashlib

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from .models import LatestScore, Submission


def derived_key(file_sha: str, n: int) -> str:
    """The stored key of the n-th (n >= 1) further row of one file for one method and case."""
    return hashlib.sha256(f"{file_sha}:{n}".encode()).hexdigest()


def _stored_keys(session: Session, method_id: int, case_pk: int) -> list[str]:
    return list(session.scalars(select(Submission.sha256).where(
        Submission.method_id == method_id, Submission.case_id == case_pk)))


def _keys_of(file_sha: str, n_rows: int) -> list[str]:
    return [file_sha] + [derived_key(file_sha, n) for n in range(1, n_rows + 1)]


def new_key(session: Session, method_id: int, case_pk: int, file_sha: str) -> str:
    """The key to store for a new row of this file: its sha256 if free, else the first free derived key."""
    taken = set(_stored_keys(session, method_id, case_pk))
    n = 0
    key = file_sha
    while key in taken:
        n += 1
        key = derived_key(file_sha, n)
    return key


def rows_of_file(session: Session, method_id: int, case_pk: int, file_sha: str) -> list[Submission]:
    """Every submission of this method and case whose uploaded file has this sha256, newest first."""
    n = len(_stored_keys(session, method_id, case_pk))
    return list(session.scalars(select(Submission).where(
        Submission.method_id == method_id, Submission.case_id == case_pk,
        Submission.sha256.in_(_keys_of(file_sha, n))).order_by(Submission.id.desc())))


def file_sha256(session: Session, sub: Submission) -> str:
    """The sha256 of the file a submission uploaded (its stored key, or the file hash it derives from)."""
    siblings = [k for k in _stored_keys(session, sub.method_id, sub.case_id) if k != sub.sha256]
    for k in siblings:
        if any(derived_key(k, n) == sub.sha256 for n in range(1, len(siblings) + 1)):
            return k
    return sub.sha256


def superseded_by(session: Session, sub: Submission) -> int | None:
    """The newer submission of the same method and case that the board shows instead of ``sub``, if any."""
    on_board = session.scalar(select(func.max(LatestScore.submission_id)).where(
        LatestScore.method_id == sub.method_id, LatestScore.case_id == sub.case_id))
    return on_board if on_board is not None and on_board > sub.id else None


def same_declaration(sub: Submission, declared) -> bool:
    """Whether a submission was declared with the same convention, frame and units."""
    return (sub.convention, sub.frame, sub.units) == (declared.convention, declared.frame, declared.units)


def find_duplicate(session: Session, method_id: int, case_pk: int, file_sha: str, declared=None) -> Submission | None:
    """The submission an upload repeats: same file, same declaration (when given), not superseded."""
    for sub in rows_of_file(session, method_id, case_pk, file_sha):
        if (declared is None or same_declaration(sub, declared)) and superseded_by(session, sub) is None:
            return sub
    return None
