"""Initial registry schema: components, versions, aliases, lineage edges.

Revision ID: 0001
Revises:
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "components",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("kind", "name", name="uq_components_kind_name"),
    )
    op.create_table(
        "versions",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("component_id", sa.Integer(),
                  sa.ForeignKey("components.id", name="fk_versions_component_id_components"), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("size", sa.BigInteger(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("deleted_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("algo", sa.String(64), nullable=True),
        sa.Column("env_id", sa.String(200), nullable=True),
        sa.Column("obs_dim", sa.Integer(), nullable=True),
        sa.Column("act_dim", sa.Integer(), nullable=True),
        sa.Column("action_low", sa.JSON(), nullable=True),
        sa.Column("action_high", sa.JSON(), nullable=True),
        sa.Column("dataset_digest", sa.String(64), nullable=True),
        sa.Column("normstats_digest", sa.String(64), nullable=True),
        sa.Column("manifest_json", sa.Text(), nullable=False),
        sa.Column("manifest_digest", sa.String(64), nullable=False),
        sa.UniqueConstraint("component_id", "version", name="uq_versions_component_version"),
        sa.CheckConstraint("status IN ('ready', 'deleted')", name="ck_versions_status"),
        sa.CheckConstraint("version >= 1", name="ck_versions_version_positive"),
    )
    op.create_index("ix_versions_sha256", "versions", ["sha256"])
    op.create_index("ix_versions_dataset_digest", "versions", ["dataset_digest"])
    op.create_table(
        "aliases",
        sa.Column("component_id", sa.Integer(),
                  sa.ForeignKey("components.id", name="fk_aliases_component_id_components"), primary_key=True),
        sa.Column("alias", sa.String(64), primary_key=True),
        sa.Column("version_id", sa.Integer(), sa.ForeignKey("versions.id", name="fk_aliases_version_id_versions"),
                  nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "lineage_edges",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("child_id", sa.Integer(), sa.ForeignKey("versions.id", name="fk_lineage_edges_child_id_versions"),
                  nullable=False),
        sa.Column("relation", sa.String(32), nullable=False),
        sa.Column("parent_id", sa.Integer(), sa.ForeignKey("versions.id", name="fk_lineage_edges_parent_id_versions"),
                  nullable=True),
        sa.Column("parent_kind", sa.String(16), nullable=False),
        sa.Column("parent_name", sa.String(100), nullable=False),
        sa.Column("parent_version", sa.Integer(), nullable=False),
        sa.Column("parent_sha256", sa.String(64), nullable=False),
        sa.Column("attrs", sa.JSON(), nullable=False),
        sa.UniqueConstraint("child_id", "relation", "parent_kind", "parent_name", "parent_sha256",
                            name="uq_lineage_edges_child_relation_parent"),
    )
    op.create_index("ix_lineage_edges_parent_id", "lineage_edges", ["parent_id"])


def downgrade() -> None:
    op.drop_table("lineage_edges")
    op.drop_table("aliases")
    op.drop_index("ix_versions_dataset_digest", table_name="versions")
    op.drop_index("ix_versions_sha256", table_name="versions")
    op.drop_table("versions")
    op.drop_table("components")
