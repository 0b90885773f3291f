"""Our full-size official-layout skinning models hold exactly the official state dicts' keys, shapes and dtypes, and
the loader's checked mapping names every missing / unexpected / mis-shaped key.

Built on the meta device (no memory, no weights) and converted to the official names with the rules the loader
uses (services.official.skinning); compared with the manifests the official classes produced
(tests/fixtures/puppeteer_compat/manifests): depth 1 (596 keys), depth 2 (670), PartField (203). Buffers
(``skeleton_condition.basis``, ``point_embed_pe.basis``) are part of the state dicts and are checked too."""
from __future__ import annotations

import json

import pytest
import torch

from services.official.michelangelo import CheckpointError
from services.official.skinning import (load_official_skin_state_dict, official_to_ours, ours_to_official,
                                        to_official_state_dict)
from services.skinning.model import SkinConfig, SkinningNet
from services.skinning.partfield import PartField, PartFieldConfig
from tests.unit.official import FIX



def _manifest(name: str) -> dict:
    return json.loads((FIX / "manifests" / name).read_text())


def _entries(m: dict) -> dict[str, tuple[tuple[int, ...], str]]:
    return {e["key"]: (tuple(e["shape"]), e["dtype"]) for e in m["keys"]}


def _ours(sd: dict) -> dict[str, tuple[tuple[int, ...], str]]:
    return {k: (tuple(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in sd.items()}


def _compare(want: dict, got: dict) -> None:
    assert sorted(set(want) - set(got)) == [], "missing"
    assert sorted(set(got) - set(want)) == [], "extra"
    assert {k: (got[k], want[k]) for k in want if want[k] != got[k]} == {}


@pytest.mark.parametrize("depth,name,n", [(1, "puppeteer_skin_w_diverse_pose_depth1.manifest.json", 596),
                                          (2, "puppeteer_skin_w_diverse_pose_depth2.manifest.json", 670)])
def test_full_skinning_model_matches_the_manifest_exactly(depth, name, n):
    m = _manifest(name)
    want = _entries(m)
    assert len(want) == m["num_keys"] == n
    with torch.device("meta"):
        model = SkinningNet(SkinConfig.official(depth=depth))
    got = _ours(to_official_state_dict(model))
    _compare(want, got)
    assert set(m["buffers_in_state_dict"]) <= set(got)
    # the head alone is the "number of params" main.py prints
    head = sum(p.numel() for k, p in model.named_parameters() if not k.startswith(("encoder.", "part_field.")))
    assert head == {1: 44_338_570, 2: 87_657_235}[depth]


def test_full_partfield_matches_the_manifest_exactly():
    m = _manifest("partfield_model_objaverse.manifest.json")
    want = _entries(m)
    assert len(want) == m["num_keys"] == 203
    with torch.device("meta"):
        pf = PartField(PartFieldConfig())
    got = _ours(pf.state_dict())
    _compare(want, got)
    assert list(got) == list(want)  # same order as well
    assert sum(p.numel() for p in pf.parameters()) == m["unique_parameters"] == 106_914_881


def test_key_renaming_round_trips():
    with torch.device("meta"):
        model = SkinningNet(SkinConfig.official(depth=2))
    for k in model.state_dict():
        if not k.startswith("encoder."):
            assert official_to_ours(ours_to_official(k)) == k, k


# -- the checked mapping: errors name the key ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_sd():
    return torch.load(FIX / "tiny" / "tiny_skin_depth1.pth", map_location="cpu", weights_only=True)["model"]


def _load(sd):
    return load_official_skin_state_dict(sd)


@pytest.mark.parametrize("key", ["blocks.0.cross_attn_pj.fn.to_kv.weight", "point_embed_pe.basis",
                                 "point_embed.model.pvcnn.unet_encoder.conv_final.bias",
                                 "point_encoder.model.shape_model.encoder.ln_post.weight",
                                 "point_encoder.model.shape_projection"])
def test_missing_key_is_named(tiny_sd, key):
    sd = dict(tiny_sd)
    del sd[key]
    with pytest.raises(CheckpointError, match=key.replace(".", r"\.")):
        _load(sd)


@pytest.mark.parametrize("key", ["blocks.0.extra.weight", "point_embed.model.pvcnn.surprise",
                                 "point_encoder.model.shape_model.encoder.bogus"])
def test_unexpected_key_is_named(tiny_sd, key):
    sd = dict(tiny_sd)
    sd[key] = torch.zeros(3)
    with pytest.raises(CheckpointError, match=key.replace(".", r"\.")):
        _load(sd)


@pytest.mark.parametrize("key", ["proj.2.weight", "blocks.0.ff_jp.fn.net.0.bias",
                                 "point_embed.model.triplane_transformer.mlp.0.weight"])
def test_wrong_shape_is_named(tiny_sd, key):
    sd = dict(tiny_sd)
    sd[key] = torch.zeros(*[s + 1 for s in sd[key].shape])
    with pytest.raises(CheckpointError, match=key.replace(".", r"\.")):
        _load(sd)


def test_not_a_skinning_file(tmp_path):
    from services.official.skinning import load_official_skin
    p = tmp_path / "x.pth"
    torch.save({"state_dict": {}}, p)
    with pytest.raises(CheckpointError, match="'model'"):
        load_official_skin(p)
