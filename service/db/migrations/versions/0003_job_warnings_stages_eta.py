"""jobs: warnings, stage reports and the estimate of the time left

A failed job's warnings and the reports of the stages that finished before the failure are
readable (issue 10), and a running job says how long it has left.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17 11:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("eta_seconds", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("warnings", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("stages", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("stages")
        batch_op.drop_column("warnings")
        batch_op.drop_column("eta_seconds")
