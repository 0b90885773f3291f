"""An API app on a real job store and blob store (embedded: SQLite + local dir), with the broker replaced by a
recorder: these tests exercise the HTTP layer; tests/e2e runs real workers behind a real broker."""
from __future__ import annotations

import io
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.pipeline.backend import open_backend
from services.settings import Limits, Settings

REPO = Path(__file__).resolve().parents[2]
FISH_GLB = REPO / "examples" / "fish" / "fish.glb"
FISH_VIDEO = REPO / "examples" / "fish" / "input.mp4"

CUBE_OBJ = b"""v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1
f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8
"""


def make_settings(tmp_path: Path, **limits) -> Settings:
    # an empty models dir: what a server without checkpoints answers (the repo's models/ ships some)
    return Settings(data_dir=tmp_path / "data", database_url=None, redis_url=None, s3_endpoint_url=None,
                    models_dir=tmp_path / "models", limits=Limits(**limits))


class Harness:
    def __init__(self, tmp_path: Path, **limits) -> None:
        self.settings = make_settings(tmp_path, **limits)
        self.backend = open_backend(self.settings)
        self.enqueued: list[tuple[str, str]] = []
        self.app = create_app(self.settings, backend=self.backend, enqueue=lambda j, s: self.enqueued.append((j, s)),
                              broker_ping=lambda: None)
        self.client = TestClient(self.app)

    def upload(self, data: bytes, name: str = "file.bin", headers=None):
        return self.client.post("/v1/uploads", files={"file": (name, io.BytesIO(data))}, headers=headers or {})

    def upload_ok(self, data: bytes, name: str = "file.bin", headers=None) -> dict:
        r = self.upload(data, name, headers)
        assert r.status_code == 201, r.text
        return r.json()


@pytest.fixture
def harness(tmp_path):
    h = Harness(tmp_path)
    yield h
    h.client.close()


@pytest.fixture
def make_harness(tmp_path):
    made = []

    def make(**limits):
        h = Harness(tmp_path / f"h{len(made)}", **limits)
        made.append(h)
        return h

    yield make
    for h in made:
        h.client.close()


def assert_problem(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["code"] == code and body["status"] == status and body["title"]
    return body
