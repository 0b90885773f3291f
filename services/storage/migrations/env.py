"""Alembic environment: runs on the connection that services.storage.migrate hands over, in one transaction."""
from __future__ import annotations

from alembic import context

from services.storage.models import Base

MIGRATION_LOCK = 0x5033445F4D494752  # any fixed bigint; "P3D_MIGR"

connection = context.config.attributes["connection"]
# batch mode lets future ALTERs work on SQLite (copy-and-move); compare_type makes autogenerate see type changes
context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True, compare_type=True)
with context.begin_transaction():
    if connection.dialect.name == "postgresql":
        connection.exec_driver_sql(f"SELECT pg_advisory_xact_lock({MIGRATION_LOCK})")
    context.run_migrations()
