"""Participants carry a version, incremented by every write (the compare-and-set of concurrent sessions).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15

Existing rows start at version 1. See physiopose.service.sharing for what wins when two sessions of one
participant store at once.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("version", sa.Integer, nullable=False, server_default="1"))


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("version")
