"""Shared fixtures: the read-only ``shared/`` folder beside the repository, and ``tests/fixtures``."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` (DESIGN.md, reference/, data/); tests that need it are skipped where it is absent."""
    path = REPO.parent / "shared"
    if not path.is_dir():
        pytest.skip(f"{path} is not there")
    return path


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    """``tests/fixtures``: small files committed with the tests (licences and sources in its README.md)."""
    return REPO / "tests" / "fixtures"


@pytest.fixture(scope="session")
def pack_glb():
    """``pack_glb(header: dict, binary: bytes) -> bytes``: a GLB container around a glTF JSON and a BIN chunk."""
    from tests.helpers_gltf import pack_glb as pack

    return pack
