"""Storage: blobs (blobs.BlobStore; blob_local.LocalBlobStore, blob_s3.S3BlobStore; blob_keys for the key layout)
and the job store (jobstore.JobStore on SQLite or PostgreSQL; migrate.upgrade applies the schema; records holds
what it returns; errors the typed failures). Nothing here imports api or workers."""
