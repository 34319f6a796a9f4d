"""Hub server (issue 14): access tokens, and who made each version and alias move.

Purely additive: two nullable columns (existing rows keep NULL, "written locally") and one new
table, so an existing hub upgrades in place with ``modhub db upgrade`` and loses nothing.

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("versions") as batch:
        batch.add_column(sa.Column("created_by", sa.String(100), nullable=True))
    with op.batch_alter_table("alias_events") as batch:
        batch.add_column(sa.Column("actor", sa.String(100), nullable=True))
    op.create_table(
        "api_tokens",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("scope", sa.String(16), nullable=False),
        sa.Column("secret_sha256", sa.String(64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.UniqueConstraint("name", name="uq_api_tokens_name"),
        sa.UniqueConstraint("secret_sha256", name="uq_api_tokens_secret_sha256"),
        sa.CheckConstraint("scope IN ('read', 'write', 'admin')", name="ck_api_tokens_scope"),
    )


def downgrade() -> None:
    op.drop_table("api_tokens")
    with op.batch_alter_table("alias_events") as batch:
        batch.drop_column("actor")
    with op.batch_alter_table("versions") as batch:
        batch.drop_column("created_by")
