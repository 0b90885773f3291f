"""Pytest fixtures backed by real storage servers: a moto S3 server on a free loopback port, a PostgreSQL
database created for the test session (and dropped after it), SQLite files under tmp_path.

PostgreSQL is reached through P3D_TEST_POSTGRES_URL (default postgresql://postgres@127.0.0.1:5432/postgres,
an account allowed to CREATE DATABASE); the PostgreSQL cases are skipped, with the reason, when it is down.
"""
from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import psycopg
import pytest
from moto.server import ThreadedMotoServer
from sqlalchemy.engine import make_url

from services.storage.blob_local import LocalBlobStore
from services.storage.blob_s3 import S3BlobStore
from services.storage.blobs import BlobStore
from services.storage.jobstore import JobStore
from services.storage.migrate import upgrade

__all__ = [  # the fixtures, for ``from tests.storage_servers import *`` in a conftest
    "s3_endpoint", "s3_blobs", "local_blobs", "blob_store", "postgres_url", "sqlite_url", "database_url", "jobstore"
]

POSTGRES_ADMIN_URL = os.environ.get("P3D_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/postgres")
S3_CREDENTIALS = ("testing", "testing")  # moto accepts any credentials
TABLES = ("webhook_deliveries", "webhook_endpoints", "idempotency_keys", "jobs", "uploads", "api_keys", "tenants")


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[str]:
    """``http://127.0.0.1:PORT`` of a moto S3 server running in a thread of the test process."""
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


@pytest.fixture
def s3_blobs(s3_endpoint: str) -> S3BlobStore:
    """An S3 blob store on a bucket of its own (created by the store)."""
    return S3BlobStore(s3_endpoint, f"p3d-test-{uuid.uuid4().hex[:12]}", *S3_CREDENTIALS, region="us-east-1")


@pytest.fixture
def local_blobs(tmp_path: Path) -> LocalBlobStore:
    return LocalBlobStore(tmp_path / "blobs")


@pytest.fixture(params=["local", "s3"])
def blob_store(request: pytest.FixtureRequest) -> BlobStore:
    """Each blob-store test runs against both implementations."""
    return request.getfixturevalue(f"{request.param}_blobs")


def _admin_connection() -> psycopg.Connection:
    try:
        return psycopg.connect(POSTGRES_ADMIN_URL, autocommit=True, connect_timeout=3)
    except psycopg.OperationalError as exc:
        pytest.skip(f"PostgreSQL not reachable at {POSTGRES_ADMIN_URL}: {exc}")


@contextmanager
def fresh_postgres_database() -> Iterator[str]:
    """The URL of a new, empty database ``p3d_test_<random>``; dropped (connections and all) on exit."""
    name = f"p3d_test_{uuid.uuid4().hex[:12]}"
    with _admin_connection() as admin:
        admin.execute(f'CREATE DATABASE "{name}"')
        try:
            yield make_url(POSTGRES_ADMIN_URL).set(database=name).render_as_string(hide_password=False)
        finally:
            admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """A migrated PostgreSQL database shared by the session; the ``database_url`` fixture empties it per test."""
    with fresh_postgres_database() as url:
        upgrade(url)
        yield url


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    """A SQLite file that does not exist yet (no schema)."""
    return f"sqlite:///{tmp_path / 'jobs.db'}"


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A migrated, empty job-store database: a new SQLite file, or the session's PostgreSQL database emptied."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'jobs.db'}"
        upgrade(url)
        return url
    url = request.getfixturevalue("postgres_url")
    with psycopg.connect(make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)) as conn:
        conn.execute(f"TRUNCATE {', '.join(TABLES)}")
    return url


@pytest.fixture
def jobstore(database_url: str) -> Iterator[JobStore]:
    store = JobStore(database_url)
    yield store
    store.close()
