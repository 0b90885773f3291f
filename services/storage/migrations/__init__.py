"""Alembic scripts of the job store (a package so that wheels carry them); run them with services.storage.migrate."""
