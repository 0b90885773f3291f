"""openapi.yaml is generated from the app: `python -m api.openapi > openapi.yaml`; a test keeps them equal."""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import yaml


def spec() -> dict:
    from api.app import create_app
    from services.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(Settings(data_dir=Path(tmp), database_url=None, redis_url=None, s3_endpoint_url=None),
                         enqueue=lambda *_: None, broker_ping=lambda: None)
        return app.openapi()


def dump() -> str:
    return yaml.safe_dump(spec(), sort_keys=False, allow_unicode=True, width=120)


if __name__ == "__main__":
    sys.stdout.write(dump())
