"""Stored compatibility reports and evaluation results (issue 5).

The same question is never computed twice, and both tables pin the blobs they name against gc.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "compat_reports",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("guidance_sha256", sa.String(64), nullable=False),
        sa.Column("diffusion_sha256", sa.String(64), nullable=False),
        sa.Column("checker_version", sa.String(64), nullable=False),
        sa.Column("requires", sa.String(200), nullable=False),
        sa.Column("verdict", sa.String(8), nullable=False),
        sa.Column("guidance_ref", sa.String(200), nullable=False),
        sa.Column("diffusion_ref", sa.String(200), nullable=False),
        sa.Column("report_json", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("guidance_sha256", "diffusion_sha256", "checker_version", "requires",
                            name="uq_compat_reports_question"),
    )
    op.create_index("ix_compat_reports_verdict", "compat_reports", ["verdict"])
    op.create_index("ix_compat_reports_diffusion_sha256", "compat_reports", ["diffusion_sha256"])
    op.create_table(
        "eval_results",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("eval_key", sa.String(64), nullable=False),
        sa.Column("composition_key", sa.String(64), nullable=False),
        sa.Column("policy_sha256", sa.String(64), nullable=True),
        sa.Column("diffusion_sha256", sa.String(64), nullable=False),
        sa.Column("guidance_sha256", sa.String(64), nullable=True),
        sa.Column("guidance2_sha256", sa.String(64), nullable=True),
        sa.Column("settings_digest", sa.String(64), nullable=False),
        sa.Column("policy_ref", sa.String(200), nullable=True),
        sa.Column("diffusion_ref", sa.String(200), nullable=False),
        sa.Column("guidance_ref", sa.String(200), nullable=True),
        sa.Column("guidance2_ref", sa.String(200), nullable=True),
        sa.Column("composition_json", sa.Text(), nullable=False),
        sa.Column("env_id", sa.String(200), nullable=False),
        sa.Column("env_version", sa.String(16), nullable=True),
        sa.Column("env_digest", sa.String(64), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("seeds_json", sa.Text(), nullable=False),
        sa.Column("episodes", sa.Integer(), nullable=False),
        sa.Column("num_envs", sa.Integer(), nullable=False),
        sa.Column("normalized_mean", sa.Float(), nullable=True),
        sa.Column("normalized_std", sa.Float(), nullable=True),
        sa.Column("normalized_ci_low", sa.Float(), nullable=True),
        sa.Column("normalized_ci_high", sa.Float(), nullable=True),
        sa.Column("return_mean", sa.Float(), nullable=False),
        sa.Column("return_std", sa.Float(), nullable=False),
        sa.Column("returns_json", sa.Text(), nullable=False),
        sa.Column("result_json", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("eval_key", name="uq_eval_results_eval_key"),
    )
    op.create_index("ix_eval_results_composition_key", "eval_results", ["composition_key"])


def downgrade() -> None:
    op.drop_index("ix_eval_results_composition_key", table_name="eval_results")
    op.drop_table("eval_results")
    op.drop_index("ix_compat_reports_diffusion_sha256", table_name="compat_reports")
    op.drop_index("ix_compat_reports_verdict", table_name="compat_reports")
    op.drop_table("compat_reports")
