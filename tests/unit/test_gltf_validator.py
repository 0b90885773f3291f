"""gltf_validator: reports from the real Khronos validator, and assert_valid failing on tampered files."""
from __future__ import annotations

import numpy as np
import pygltflib as gl
import pytest

from services.assets import gltf_validator as gv
from services.assets.glb_writer import encode_glb
from tests.helpers_gltf import fish, load_gltf

MESH, RIG = fish()
GOOD, _ = encode_glb(MESH, RIG)


def _resave(g: gl.GLTF2) -> bytes:
    return b"".join(g.save_to_bytes())


def test_good_file_from_path_and_bytes(tmp_path):
    path = tmp_path / "fish.glb"
    path.write_bytes(GOOD)
    from_path, from_bytes = gv.validate_many([path, GOOD])
    assert gv.summary(from_path) == gv.summary(from_bytes) == {
        "errors": 0, "warnings": 0, "infos": 0, "hints": 0, "codes": []
    }
    assert from_path["uri"] == "fish.glb" and from_path["mimeType"] == "model/gltf-binary"
    assert gv.validate_many([]) == []
    gv.assert_valid(gv.validate_glb(path), max_warnings=0)


def test_skinned_mesh_transform_is_a_forbidden_warning():
    g = load_gltf(GOOD)
    g.nodes[0].translation = [1.0, 0.0, 0.0]
    report = gv.validate_glb(_resave(g))
    assert gv.summary(report)["codes"] == ["NODE_SKINNED_MESH_LOCAL_TRANSFORMS"]
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 1
    with pytest.raises(gv.GltfValidationError, match="NODE_SKINNED_MESH_LOCAL_TRANSFORMS"):
        gv.assert_valid(report)
    gv.assert_valid(report, forbid_warnings=())
    with pytest.raises(gv.GltfValidationError, match="at most 0 allowed"):
        gv.assert_valid(report, forbid_warnings=(), max_warnings=0)


def test_unnormalised_weights_are_an_error():
    g = load_gltf(GOOD)
    view = g.bufferViews[g.accessors[g.meshes[0].primitives[0].attributes.WEIGHTS_0].bufferView]
    blob = bytearray(g.binary_blob())
    w = np.frombuffer(blob, np.uint16, view.byteLength // 2, view.byteOffset).copy()
    blob[view.byteOffset : view.byteOffset + view.byteLength] = (w // 2).tobytes()
    g.set_binary_blob(bytes(blob))
    report = gv.validate_glb(_resave(g))
    assert "ACCESSOR_WEIGHTS_NON_NORMALIZED" in gv.summary(report)["codes"]
    with pytest.raises(gv.GltfValidationError, match="ACCESSOR_WEIGHTS_NON_NORMALIZED"):
        gv.assert_valid(report, forbid_warnings=())


def test_unreadable_input_raises():
    with pytest.raises(RuntimeError, match="could not detect glTF format"):
        gv.validate_glb(b"not a gltf file")


def test_missing_package_or_node_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(gv, "PACKAGE", tmp_path / "missing" / "package.json")
    with pytest.raises(gv.ValidatorUnavailable, match="npm ci"):
        gv.validate_glb(GOOD)
    monkeypatch.delenv("PUPPETEER3D_NODE", raising=False)
    monkeypatch.setattr(gv.shutil, "which", lambda name: None)
    with pytest.raises(gv.ValidatorUnavailable, match="node is not on PATH"):
        gv.validate_glb(GOOD)
