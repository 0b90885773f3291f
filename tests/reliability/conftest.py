from tests.storage_servers import s3_endpoint  # noqa: F401  (the moto S3 server fixture)
