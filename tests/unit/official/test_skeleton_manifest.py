"""Our full-size official-layout models hold exactly the official state dicts' keys, shapes and dtypes.

Built on the meta device (no memory, no weights) and converted to the official key names with the same rules the
loader uses; compared with the manifests the official classes produced (tests/fixtures/puppeteer_compat/manifests).
The Michelangelo keys that are loaded but never used (geo_decoder.*, shape_projection) are not modules of ours:
they are accounted for explicitly (KNOWN_UNUSED) and the loader still requires them in a file."""
from __future__ import annotations

import hashlib
import json

import pytest
import torch

from services.official.michelangelo import KNOWN_UNUSED, official_key_shapes
from services.official.skeleton import ENCODER_PREFIX, TIED, expected_official_shapes, official_state_dict
from services.skeleton.model import SkeletonModel, SkeletonModelConfig
from services.skeleton.shape_encoder import ShapeEncoderConfig
from tests.unit.official import FIX, SHARED



def _manifest(name: str) -> dict:
    return json.loads((FIX / "manifests" / name).read_text())


def _entries(m: dict) -> dict[str, tuple[tuple[int, ...], str]]:
    return {e["key"]: (tuple(e["shape"]), e["dtype"]) for e in m["keys"]}


def test_full_skeleton_matches_the_manifest_exactly():
    m = _manifest("puppeteer_skeleton_w_diverse_pose.manifest.json")
    want = _entries(m)
    assert len(want) == m["num_keys"] == 702
    cfg = SkeletonModelConfig.official()
    got = {k: (s, str(d).removeprefix("torch.")) for k, (s, d) in expected_official_shapes(cfg).items()}
    assert sorted(set(want) - set(got)) == [] and sorted(set(got) - set(want)) == []
    assert {k: v for k, v in got.items() if want[k] != v} == {}
    assert m["tied_keys"] == TIED


def test_full_skeleton_parameter_counts():
    m = _manifest("puppeteer_skeleton_w_diverse_pose.manifest.json")
    with torch.device("meta"):
        model = SkeletonModel(SkeletonModelConfig.official())
    unused = sum(torch.Size(s).numel() for k, s in official_key_shapes(model.cfg.encoder, ENCODER_PREFIX).items()
                 if k[len(ENCODER_PREFIX):].startswith(KNOWN_UNUSED))
    assert model.num_parameters() + unused == m["unique_parameters"] == 490_061_441  # tied head counted once
    enc = sum(p.numel() for p in model.encoder.parameters())
    assert enc + unused == m["unique_parameters_by_prefix"]["point_encoder (Michelangelo)"]
    assert model.head.weight is model.tok_emb.weight
    official = official_state_dict(model.state_dict(), model.cfg)
    assert all(k in official for k in (*TIED, *TIED.values()))


def test_michelangelo_matches_the_shapevae_manifest():
    m = _manifest("michelangelo_shapevae-256.manifest.json")
    want = _entries(m)
    assert len(want) == m["num_keys"] == 308
    got = official_key_shapes(ShapeEncoderConfig.official(), "")
    assert sorted(set(want) - set(got)) == [] and sorted(set(got) - set(want)) == []
    assert {k: s for k, s in got.items() if want[k][0] != s} == {}
    assert {d for _, d in want.values()} == {"float32"}


def test_skeleton_manifest_and_tiny_file_share_key_order_patterns():
    """The tiny file's keys are a subset of the full key set once layer counts are ignored (same names)."""
    import re
    full = {re.sub(r"\.\d+\.", ".N.", e["key"]) for e in _manifest(
        "puppeteer_skeleton_w_diverse_pose.manifest.json")["keys"]}
    tiny = torch.load(FIX / "tiny" / "tiny_skeleton.pth", map_location="cpu", weights_only=True)["model"]
    assert {re.sub(r"\.\d+\.", ".N.", k) for k in tiny} == full


@pytest.mark.skipif(not SHARED.is_dir(), reason="no ../shared beside the repository")
def test_fixtures_are_identical_to_shared():
    for f in sorted(p for p in FIX.rglob("*") if p.is_file() and p.suffix != ".md" and "LICENSE" not in p.name):
        src = SHARED / f.relative_to(FIX)
        assert src.is_file(), f"{src} is missing"
        assert hashlib.sha256(f.read_bytes()).digest() == hashlib.sha256(src.read_bytes()).digest(), f
