"""Open streams record their worker's host name (stale rows of a crashed worker are recognised at once).

Revision ID: 0002
Revises: 0001
Create Date: 2025-02-01

API keys need no migration for the HMAC-SHA-256 hashes: the ``hash`` column holds both forms, and a legacy scrypt
hash is replaced on its key's first successful use (``physiopose.service.auth``).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("active_streams") as batch:
        batch.add_column(sa.Column("host", sa.String(255), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("active_streams") as batch:
        batch.drop_column("host")
