"""Database models (SQLAlchemy 2.0). The schema itself comes only from the Alembic migrations."""
from __future__ import annotations

from datetime import datetime, timezone

from sqlalchemy import (JSON, BigInteger, Boolean, DateTime, Float, ForeignKey, Index, Integer, String, Text,
                        UniqueConstraint, event)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

STATUSES = ("queued", "scoring", "scored", "failed")
VISIBILITIES = ("public", "hidden")


def utcnow() -> datetime:
    """Naive UTC: stored the same way on SQLite and PostgreSQL."""
    return datetime.now(timezone.utc).replace(tzinfo=None)


class Base(DeclarativeBase):
    type_annotation_map = {dict: JSON, list: JSON}


class Team(Base):
    __tablename__ = "teams"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    key_id: Mapped[str] = mapped_column(String(32), unique=True)  # public half of the token
    token_hash: Mapped[str] = mapped_column(String(64))  # sha256 hex of the secret half
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    methods: Mapped[list["Method"]] = relationship(back_populates="team")


class Method(Base):
    __tablename__ = "methods"
    __table_args__ = (UniqueConstraint("team_id", "name", name="uq_methods_team_name"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    team_id: Mapped[int] = mapped_column(ForeignKey("teams.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(100))
    description: Mapped[str] = mapped_column(Text, default="")
    url: Mapped[str] = mapped_column(String(500), default="")
    version: Mapped[str] = mapped_column(String(100), default="")
    parameters: Mapped[dict] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    team: Mapped[Team] = relationship(back_populates="methods")


class Suite(Base):
    __tablename__ = "suites"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    visibility: Mapped[str] = mapped_column(String(16), default="public")  # hidden if any case is hidden
    released: Mapped[bool] = mapped_column(Boolean, default=False)  # per-case scores of a hidden suite shown
    # Bumped on every release, hide or visibility change (crud.set_release, register_bundle): every
    # cached response about this suite records it and is refused once it differs.
    generation: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    cases: Mapped[list["Case"]] = relationship(back_populates="suite")

    @property
    def per_case_scores_visible(self) -> bool:
        """Whether per-case scores may be shown: the suite is public or released."""
        return self.visibility == "public" or self.released


@event.listens_for(Suite.released, "set")
@event.listens_for(Suite.visibility, "set")
def _visibility_changed(suite: Suite, value, old, _initiator) -> None:
    """Any ORM change of ``released`` or ``visibility`` (crud.set_release, register_bundle, the admin
    CLI setting the attribute itself) is a generation change. Bulk UPDATE statements bypass this."""
    if value != old:  # on a new suite, old is NO_VALUE: a harmless bump before its first flush
        suite.generation = (suite.generation or 0) + 1


class Case(Base):
    __tablename__ = "cases"
    id: Mapped[int] = mapped_column(primary_key=True)
    case_id: Mapped[str] = mapped_column(String(200), unique=True)
    suite_id: Mapped[int] = mapped_column(ForeignKey("suites.id", ondelete="CASCADE"), index=True)
    path: Mapped[str] = mapped_column(Text)
    grid: Mapped[dict] = mapped_column(JSON)
    n_voxels: Mapped[int] = mapped_column(Integer)
    organs: Mapped[list] = mapped_column(JSON, default=list)
    load_kind: Mapped[str] = mapped_column(String(32), default="")
    load_scale: Mapped[float | None] = mapped_column(Float, nullable=True)
    magnitude_mm: Mapped[float | None] = mapped_column(Float, nullable=True)  # max |u| in the domain
    split: Mapped[str] = mapped_column(String(16), default="test")
    visibility: Mapped[str] = mapped_column(String(16), default="public")
    stats: Mapped[dict] = mapped_column(JSON, default=dict)
    solver_version: Mapped[str] = mapped_column(String(100), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    suite: Mapped[Suite] = relationship(back_populates="cases")

    @property
    def truth_self_score(self) -> dict:
        """Scores of the truth against itself, from the case's stats ({} if absent)."""
        return (self.stats or {}).get("truth_self_score") or {}


class Submission(Base):
    __tablename__ = "submissions"
    __table_args__ = (
        UniqueConstraint("method_id", "case_id", "sha256", name="uq_submissions_method_case_sha"),
        Index("ix_submissions_status_lease", "status", "lease_expires_at"),
    )
    id: Mapped[int] = mapped_column(primary_key=True)
    method_id: Mapped[int] = mapped_column(ForeignKey("methods.id", ondelete="CASCADE"), index=True)
    case_id: Mapped[int] = mapped_column(ForeignKey("cases.id", ondelete="CASCADE"), index=True)
    file_path: Mapped[str] = mapped_column(Text)  # relative to DATA_DIR
    filename: Mapped[str] = mapped_column(String(255))  # as uploaded; only its suffix is used (format)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    format: Mapped[str] = mapped_column(String(16))
    convention: Mapped[str] = mapped_column(String(16), default="inverse")
    frame: Mapped[str] = mapped_column(String(8), default="lps")
    units: Mapped[str] = mapped_column(String(8), default="mm")
    runtime_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    warnings: Mapped[list] = mapped_column(JSON, default=list)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow, index=True)
    started_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    # liveness of the claimed attempt (service.heartbeat): who scores it ("host:pid:start") and its last beat
    scorer: Mapped[str | None] = mapped_column(String(128), nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    method: Mapped[Method] = relationship()
    case: Mapped[Case] = relationship()
    scores: Mapped[list["Score"]] = relationship(back_populates="submission", cascade="all, delete-orphan",
                                                 passive_deletes=True)


class Score(Base):
    __tablename__ = "scores"
    __table_args__ = (UniqueConstraint("submission_id", "region", "metric", name="uq_scores_sub_region_metric"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    submission_id: Mapped[int] = mapped_column(ForeignKey("submissions.id", ondelete="CASCADE"), index=True)
    region: Mapped[str] = mapped_column(String(64))
    metric: Mapped[str] = mapped_column(String(64))
    mean: Mapped[float | None] = mapped_column(Float, nullable=True)
    std: Mapped[float | None] = mapped_column(Float, nullable=True)
    median: Mapped[float | None] = mapped_column(Float, nullable=True)
    p95: Mapped[float | None] = mapped_column(Float, nullable=True)
    max: Mapped[float | None] = mapped_column(Float, nullable=True)
    # solver.scoring.METRIC_VERSION the row was computed with; 0: before versions were recorded
    metric_version: Mapped[int] = mapped_column(Integer, server_default="0")
    submission: Mapped[Submission] = relationship(back_populates="scores")


class LatestScore(Base):
    """The scores of the latest scored submission per method and case (crud.write_scores keeps it).

    The leaderboard reads this table only, so one render costs O(methods x cases) of the view,
    not O(all score rows ever written).
    """
    __tablename__ = "latest_scores"
    __table_args__ = (Index("ix_latest_scores_view", "region", "metric", "case_id"),)
    method_id: Mapped[int] = mapped_column(ForeignKey("methods.id", ondelete="CASCADE"), primary_key=True)
    case_id: Mapped[int] = mapped_column(ForeignKey("cases.id", ondelete="CASCADE"), primary_key=True)
    region: Mapped[str] = mapped_column(String(64), primary_key=True)
    metric: Mapped[str] = mapped_column(String(64), primary_key=True)
    submission_id: Mapped[int] = mapped_column(ForeignKey("submissions.id", ondelete="CASCADE"), index=True)
    mean: Mapped[float | None] = mapped_column(Float, nullable=True)
    std: Mapped[float | None] = mapped_column(Float, nullable=True)
    median: Mapped[float | None] = mapped_column(Float, nullable=True)
    p95: Mapped[float | None] = mapped_column(Float, nullable=True)
    max: Mapped[float | None] = mapped_column(Float, nullable=True)


class OutboxEntry(Base):
    """An intent to publish a submission's scoring task, written in the transaction that queues it.

    Broker mode only (service.outbox): a dispatcher publishes pending entries and deletes them; while
    the broker is down they wait here, with their attempts, backoff and last error.
    """
    __tablename__ = "outbox"
    id: Mapped[int] = mapped_column(primary_key=True)
    submission_id: Mapped[int] = mapped_column(ForeignKey("submissions.id", ondelete="CASCADE"), index=True)
    reason: Mapped[str] = mapped_column(String(16), default="upload")  # upload | rescore
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow, index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_attempt_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)  # backoff after a failure
    claimed_until: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)  # a dispatcher is sending it
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    submission: Mapped[Submission] = relationship()
