"""points: X, Y, Z nullable (a planimetric point has no Z; API.md components)

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-17 12:30:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("points", schema=None) as batch_op:
        for col in ("X", "Y", "Z"):
            batch_op.alter_column(col, existing_type=sa.Float(), nullable=True)


def downgrade() -> None:
    # A point without a coordinate cannot go back into NOT NULL columns: give it 0 there
    # (its components say the value is not given).
    for col in ("X", "Y", "Z"):
        op.execute(sa.text(f'UPDATE points SET "{col}" = 0 WHERE "{col}" IS NULL'))
    with op.batch_alter_table("points", schema=None) as batch_op:
        for col in ("X", "Y", "Z"):
            batch_op.alter_column(col, existing_type=sa.Float(), nullable=False)
