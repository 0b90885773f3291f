"""The job store and blob store chosen by the settings: embedded (SQLite + local dir) or production
(PostgreSQL/any SQLAlchemy URL + S3)."""
from __future__ import annotations

from dataclasses import dataclass

from services.settings import Settings


@dataclass
class Backend:
    settings: Settings
    store: object  # services.storage JobStore
    blobs: object  # services.storage BlobStore


def open_backend(settings: Settings) -> Backend:
    from services.storage.blob_local import LocalBlobStore
    from services.storage.blob_s3 import S3BlobStore
    from services.storage.jobstore import JobStore
    from services.storage.migrate import upgrade

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    if settings.s3_endpoint_url:
        blobs = S3BlobStore(settings.s3_endpoint_url, settings.s3_bucket, settings.s3_access_key,
                            settings.s3_secret_key, settings.s3_region)
    else:
        blobs = LocalBlobStore(settings.blob_dir)
    upgrade(settings.effective_database_url)
    return Backend(settings, JobStore(settings.effective_database_url), blobs)
