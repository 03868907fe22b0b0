"""The dispatch outbox (broker mode) and the metric version of every score row.

``outbox``: a submission queued while the broker is down keeps its intent to be published here,
written in the same transaction as the submission (service.outbox). ``scores.metric_version``:
solver.scoring.METRIC_VERSION of the code that computed the row; rows written before this
revision get 0 (unknown), so ``physreg admin rescore`` treats them as outdated.

Revision ID: 0004
Revises: 0003
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: Union[str, Sequence[str], None] = "0003"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    op.create_table(
        "outbox",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("submission_id", sa.Integer(), nullable=False),
        sa.Column("reason", sa.String(length=16), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("next_attempt_at", sa.DateTime(), nullable=True),
        sa.Column("claimed_until", sa.DateTime(), nullable=True),
        sa.Column("last_error", sa.Text(), nullable=True),
        sa.ForeignKeyConstraint(["submission_id"], ["submissions.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("outbox", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_outbox_created_at"), ["created_at"], unique=False)
        batch_op.create_index(batch_op.f("ix_outbox_submission_id"), ["submission_id"], unique=False)
    # A plain ADD COLUMN (no batch copy of the scores table): both backends add a column with a default in place.
    op.add_column("scores", sa.Column("metric_version", sa.Integer(), server_default="0", nullable=False))


def downgrade() -> None:
    # Not batch mode: on SQLite it would copy and DROP the scores table. SQLite >= 3.35 drops a column in place.
    op.execute("ALTER TABLE scores DROP COLUMN metric_version")
    with op.batch_alter_table("outbox", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_outbox_submission_id"))
        batch_op.drop_index(batch_op.f("ix_outbox_created_at"))
    op.drop_table("outbox")
