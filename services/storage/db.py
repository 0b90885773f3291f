"""Engines for SQLite (embedded) and PostgreSQL, and the mapping of transient database errors.

SQLite: WAL mode, foreign keys on, a 30 s busy timeout, and SQLAlchemy (not the sqlite3 module) emitting BEGIN
so that reads are transactional too; the engine from ``writer()`` begins with BEGIN IMMEDIATE, taking the write
lock up front so that read-then-write transactions serialise instead of failing with SQLITE_BUSY mid-way.
PostgreSQL: the psycopg 3 driver, a ping on checkout after PING_IDLE_S idle, a 5 s connect timeout, single-statement
reads in autocommit (``reader()``). Both pools hold as many connections as the API's threadpool has threads.
"""
from __future__ import annotations

import fcntl
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import DisconnectionError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from services.storage.errors import StorageUnavailable

_SQLITE_BEGIN = "p3d_sqlite_begin"
_CHECKIN = "p3d_checkin"
PING_IDLE_S = 10.0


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
        engine = create_engine(url, pool_size=10, max_overflow=10, connect_args={"connect_timeout": 5})
        event.listen(engine, "checkout", _ping_if_idle(engine))
        event.listen(engine, "checkin", _mark_checkin)
        return engine
    raise ValueError(f"unsupported database {url.get_backend_name()!r}: use sqlite or postgresql")


def reader(engine: Engine) -> Engine:
    """The same pool for single-statement reads: on PostgreSQL in autocommit (no BEGIN / COMMIT round trips per
    status poll); SQLite reads stay in a deferred transaction, which costs no round trip."""
    if engine.dialect.name == "postgresql":
        return engine.execution_options(isolation_level="AUTOCOMMIT")
    return engine


def writer(engine: Engine) -> Engine:
    """The same pool, beginning write transactions with BEGIN IMMEDIATE on SQLite (no effect elsewhere)."""
    return engine.execution_options(**{_SQLITE_BEGIN: "IMMEDIATE"})


class SqliteWriteLock:
    """Serialises the write transactions of every process on one SQLite file: a thread lock, then an flock on the
    sibling ``{database}.write.lock``. SQLite's own busy handler polls with sleeps growing to 100 ms, which with
    several API processes writing shows up as 100 ms stalls; the kernel wakes an flock waiter when the holder lets
    go. Where the lock file cannot be opened (no directory), writes go ahead unlocked and fail on connecting."""

    def __init__(self, database: str) -> None:
        self._path = f"{database}.write.lock"
        self._thread = threading.Lock()
        self._fd: int | None = None
        self._pid = 0  # an flock is shared by a forked child: reopen the file in each process

    @contextmanager
    def held(self) -> Iterator[None]:
        with self._thread:
            if self._fd is None or self._pid != os.getpid():
                try:
                    self._fd, self._pid = os.open(self._path, os.O_RDWR | os.O_CREAT, 0o644), os.getpid()
                except OSError:
                    yield
                    return
            fcntl.flock(self._fd, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(self._fd, fcntl.LOCK_UN)


def write_lock(engine: Engine):
    """A context manager factory held around every write transaction: SqliteWriteLock(...).held on a SQLite file,
    else one that does nothing (PostgreSQL's row locks need no help)."""
    if engine.dialect.name == "sqlite" and engine.url.database:
        return SqliteWriteLock(engine.url.database).held
    return nullcontext


def _ping_if_idle(engine: Engine):
    """A checkout hook: ping a pooled connection that sat idle for PING_IDLE_S or more, and have the pool replace it
    if the ping fails (a restarted or failed-over server). SQLAlchemy's pool_pre_ping would ping on every checkout:
    one more round trip for each status poll. A connection that broke while busy fails its statement instead; the
    error becomes StorageUnavailable (503, a retried task) and SQLAlchemy drops the pool's older connections."""

    def hook(dbapi_connection: Any, record: Any, _proxy: Any) -> None:
        if time.monotonic() - record.info.get(_CHECKIN, float("-inf")) < PING_IDLE_S:
            return
        try:
            engine.dialect.do_ping(dbapi_connection)
        except Exception as exc:  # any driver error: the connection is unusable
            raise DisconnectionError(f"pooled connection failed its ping: {exc}") from exc

    return hook


def _mark_checkin(_dbapi_connection: Any, record: Any) -> None:
    record.info[_CHECKIN] = time.monotonic()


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
