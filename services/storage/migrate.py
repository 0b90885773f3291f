"""Apply the job store's alembic migrations programmatically (no alembic.ini): ``upgrade(database_url)`` at
start-up, on SQLite or PostgreSQL. Safe to run from several processes at once: PostgreSQL takes an advisory lock
and SQLite a write lock (BEGIN IMMEDIATE) for the whole upgrade, which runs in one transaction.

CLI: ``python -m services.storage.migrate DATABASE_URL [REVISION]``.
"""
from __future__ import annotations

import sys
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Connection

from services.storage.db import db_errors, make_engine, writer

MIGRATIONS_DIR = Path(__file__).with_name("migrations")


def alembic_config(connection: Connection) -> Config:
    """An alembic Config bound to ``connection`` (for command.upgrade, command.revision, ...)."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.attributes["connection"] = connection
    return config


def upgrade(database_url: str, revision: str = "head") -> None:
    engine = make_engine(database_url)
    try:
        with db_errors(), writer(engine).connect() as connection:
            command.upgrade(alembic_config(connection), revision)
    finally:
        engine.dispose()


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: python -m services.storage.migrate DATABASE_URL [REVISION]")
    upgrade(*sys.argv[1:])
