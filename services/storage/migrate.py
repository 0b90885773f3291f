"""Apply the job store's alembic migrations programmatically (no alembic.ini): ``upgrade(database_url)`` at
start-up, on SQLite or PostgreSQL. Safe to run from several processes at once: PostgreSQL takes an advisory lock
and SQLite a write lock (BEGIN IMMEDIATE) for the whole upgrade, which runs in one transaction.

CLI: ``python -m services.storage.migrate DATABASE_URL [REVISION]``.
"""
from __future__ import annotations

import fcntl
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Connection
from sqlalchemy.engine import make_url

from services.storage.db import db_errors, make_engine, writer

MIGRATIONS_DIR = Path(__file__).with_name("migrations")


def alembic_config(connection: Connection) -> Config:
    """An alembic Config bound to ``connection`` (for command.upgrade, command.revision, ...)."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.attributes["connection"] = connection
    return config


@contextmanager
def _sqlite_file_lock(database_url: str) -> Iterator[None]:
    """SQLite lives on one host: an flock on a sibling file serialises upgrades from several processes (the
    database's own write lock is taken too late to stop two processes reading the same old version)."""
    url = make_url(database_url)
    if (url.get_backend_name() != "sqlite" or not url.database or url.database == ":memory:"
            or not Path(url.database).parent.is_dir()):  # no directory: connecting fails as StorageUnavailable
        yield
        return
    with open(f"{url.database}.migrate.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def upgrade(database_url: str, revision: str = "head") -> None:
    engine = make_engine(database_url)
    try:
        with _sqlite_file_lock(database_url), db_errors(), writer(engine).connect() as connection:
            command.upgrade(alembic_config(connection), revision)
    finally:
        engine.dispose()


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: python -m services.storage.migrate DATABASE_URL [REVISION]")
    upgrade(*sys.argv[1:])
