"""Scorer liveness: submissions.scorer ("host:pid:start" of the claiming process) and heartbeat_at.

A scorer that stops beating (killed, its host gone) has its work retaken long before the lease
runs out; a restarted server retakes at once the work whose scorer process no longer exists.

Revision ID: 0003
Revises: 0002_hidden
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: Union[str, Sequence[str], None] = "0002_hidden"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    with op.batch_alter_table("submissions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("scorer", sa.String(length=128), nullable=True))
        batch_op.add_column(sa.Column("heartbeat_at", sa.DateTime(), nullable=True))


def downgrade() -> None:
    # Not batch mode: on SQLite it would copy and DROP the submissions table, and with foreign keys
    # on that DROP cascades to every score. SQLite >= 3.35 drops a column in place.
    op.execute("ALTER TABLE submissions DROP COLUMN heartbeat_at")
    op.execute("ALTER TABLE submissions DROP COLUMN scorer")
