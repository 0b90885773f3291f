"""Jobs: an index on (tenant_id, status) for the per-tenant active-job count every submission checks.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14
"""
from __future__ import annotations

from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_jobs_tenant_id_status", "jobs", ["tenant_id", "status"])


def downgrade() -> None:
    op.drop_index("ix_jobs_tenant_id_status", table_name="jobs")
