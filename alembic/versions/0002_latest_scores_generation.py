"""Latest score per method and case (the leaderboard's table) and a per-suite visibility generation.

Revision ID: 0002_hidden
Revises: 0001
Create Date: 2026-12-15 02:30:00

The backfill copies, for every (method, case), the Score rows of its latest scored submission
(highest id), which is what the leaderboard showed before this table existed.
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0002_hidden"
down_revision: Union[str, Sequence[str], None] = "0001"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

STATS = ("mean", "std", "median", "p95", "max")
BACKFILL = f"""
INSERT INTO latest_scores (method_id, case_id, region, metric, submission_id, {", ".join(STATS)})
SELECT s.method_id, s.case_id, sc.region, sc.metric, s.id, {", ".join("sc." + k for k in STATS)}
FROM submissions s JOIN scores sc ON sc.submission_id = s.id
WHERE s.status = 'scored' AND s.id = (
    SELECT MAX(s2.id) FROM submissions s2
    WHERE s2.method_id = s.method_id AND s2.case_id = s.case_id AND s2.status = 'scored')
"""


def upgrade() -> None:
    with op.batch_alter_table("suites", schema=None) as batch_op:
        batch_op.add_column(sa.Column("generation", sa.Integer(), server_default="0", nullable=False))
    op.create_table(
        "latest_scores",
        sa.Column("method_id", sa.Integer(), nullable=False),
        sa.Column("case_id", sa.Integer(), nullable=False),
        sa.Column("region", sa.String(length=64), nullable=False),
        sa.Column("metric", sa.String(length=64), nullable=False),
        sa.Column("submission_id", sa.Integer(), nullable=False),
        *[sa.Column(k, sa.Float(), nullable=True) for k in STATS],
        sa.ForeignKeyConstraint(["case_id"], ["cases.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["method_id"], ["methods.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["submission_id"], ["submissions.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("method_id", "case_id", "region", "metric"),
    )
    with op.batch_alter_table("latest_scores", schema=None) as batch_op:
        batch_op.create_index("ix_latest_scores_view", ["region", "metric", "case_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_latest_scores_submission_id"), ["submission_id"], unique=False)
    op.execute(BACKFILL)


def downgrade() -> None:
    with op.batch_alter_table("latest_scores", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_latest_scores_submission_id"))
        batch_op.drop_index("ix_latest_scores_view")
    op.drop_table("latest_scores")
    # Not batch mode: on SQLite it would copy and DROP the suites table, and with foreign keys on
    # that DROP cascades to every case, submission and score. SQLite >= 3.35 drops a column in place.
    op.execute("ALTER TABLE suites DROP COLUMN generation")
