"""Engines for SQLite (embedded) and PostgreSQL, and the mapping of transient database errors.

SQLite: WAL mode, foreign keys on, a 30 s busy timeout, and SQLAlchemy (not the sqlite3 module) emitting BEGIN
so that reads are transactional too; the engine from ``writer()`` begins with BEGIN IMMEDIATE, taking the write
lock up front so that read-then-write transactions serialise instead of failing with SQLITE_BUSY mid-way.
PostgreSQL: the psycopg 3 driver, pre-ping on checkout, a 5 s connect timeout.
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from services.storage.errors import StorageUnavailable

_SQLITE_BEGIN = "p3d_sqlite_begin"


def normalize_url(database_url: str) -> URL:
    """Plain ``postgresql://`` (or ``postgres://``) URLs get the installed psycopg 3 driver, not psycopg2."""
    url = make_url(database_url)
    if url.drivername in {"postgresql", "postgres"}:
        url = url.set(drivername="postgresql+psycopg")
    return url


def make_engine(database_url: str) -> Engine:
    url = normalize_url(database_url)
    if url.get_backend_name() == "sqlite":
        if url.database in {None, "", ":memory:"}:
            raise ValueError("an in-memory SQLite database is private to one connection: use a file path")
        # as many pooled connections as the API's threadpool has threads: no connect + PRAGMAs per request
        engine = create_engine(url, connect_args={"timeout": 30}, pool_size=10, max_overflow=10)
        event.listen(engine, "connect", _sqlite_connect)
        event.listen(engine, "begin", _sqlite_begin)
        return engine
    if url.get_backend_name() == "postgresql":
        return create_engine(url, pool_pre_ping=True, connect_args={"connect_timeout": 5})
    raise ValueError(f"unsupported database {url.get_backend_name()!r}: use sqlite or postgresql")


def writer(engine: Engine) -> Engine:
    """The same pool, beginning write transactions with BEGIN IMMEDIATE on SQLite (no effect elsewhere)."""
    return engine.execution_options(**{_SQLITE_BEGIN: "IMMEDIATE"})


def _sqlite_connect(dbapi_connection: Any, _record: Any) -> None:
    dbapi_connection.isolation_level = None  # the 'begin' hook below emits BEGIN itself
    cursor = dbapi_connection.cursor()
    for pragma in ("journal_mode=WAL", "synchronous=NORMAL", "foreign_keys=ON"):
        cursor.execute(f"PRAGMA {pragma}")
    cursor.close()


def _sqlite_begin(connection: Any) -> None:
    connection.exec_driver_sql(f"BEGIN {connection.get_execution_options().get(_SQLITE_BEGIN, 'DEFERRED')}")


@contextmanager
def db_errors() -> Iterator[None]:
    """Connection refused, dropped connections, lock timeouts and pool exhaustion become StorageUnavailable."""
    try:
        yield
    except (OperationalError, InterfaceError, PoolTimeout) as exc:
        raise StorageUnavailable(f"database: {getattr(exc, 'orig', None) or exc}") from exc
