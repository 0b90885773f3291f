import hashlib

import numpy as np

from tests.api.conftest import CUBE_OBJ, FISH_GLB, FISH_VIDEO, assert_problem


def test_glb_upload_is_typed_by_content_and_checksummed(harness):
    data = FISH_GLB.read_bytes()
    body = harness.upload_ok(data, "renamed.stl")  # the name lies; the content decides
    assert body["kind"] == "mesh" and body["format"] == "glb" and body["media_type"] == "model/gltf-binary"
    assert body["bytes"] == len(data) and body["sha256"] == hashlib.sha256(data).hexdigest()
    assert body["metadata"]["vertices"] > 1000 and body["filename"] == "renamed.stl"
    again = harness.client.get(f"/v1/uploads/{body['id']}")
    assert again.status_code == 200 and again.json()["sha256"] == body["sha256"]


def test_obj_and_video_uploads(harness):
    assert harness.upload_ok(CUBE_OBJ, "cube.obj")["metadata"] == {"vertices": 8, "faces": 12}
    video = harness.upload_ok(FISH_VIDEO.read_bytes(), "clip.mp4")
    assert video["kind"] == "video" and video["metadata"]["width"] > 0 and video["metadata"]["seconds"] > 0


def test_zip_of_an_obj_with_its_texture(harness, tmp_path):
    from tests.unit.test_archive import make_zip, textured_cube_zip

    body = harness.upload_ok(textured_cube_zip(tmp_path).read_bytes(), "cube.zip")
    assert body["kind"] == "mesh" and body["format"] == "zip" and body["media_type"] == "application/zip"
    assert body["metadata"] == {"vertices": 20, "faces": 12}  # OBJ vertices split where their UVs differ
    make_zip(tmp_path / "evil.zip", {"../../cube.obj": CUBE_OBJ})
    assert_problem(harness.upload((tmp_path / "evil.zip").read_bytes(), "evil.zip"), 422, "mesh_invalid")


def test_truncated_glb_is_rejected_and_nothing_is_stored(harness):
    r = harness.upload(FISH_GLB.read_bytes()[:5000], "fish.glb")
    body = assert_problem(r, 422, "mesh_invalid")
    assert body["detail"]
    assert not any(p.is_file() for p in (harness.settings.blob_dir).rglob("*"))


def test_non_mesh_and_empty_files_are_415(harness):
    assert_problem(harness.upload(b"hello, I am a text file\n" * 10, "x.obj"), 415, "unsupported_media_type")
    assert_problem(harness.upload(b"", "empty.glb"), 415, "unsupported_media_type")


def test_nan_vertices_are_rejected(harness):
    assert_problem(harness.upload(CUBE_OBJ.replace(b"v 1 1 1", b"v nan 1 1"), "nan.obj"), 422, "mesh_invalid")


def test_face_limit(make_harness):
    h = make_harness(mesh_faces=10)
    assert_problem(h.upload(CUBE_OBJ, "cube.obj"), 422, "too_many_faces")


def test_oversized_upload_is_413_while_streaming(make_harness):
    h = make_harness(upload_bytes=10_000)
    r = h.upload(FISH_GLB.read_bytes(), "fish.glb")
    assert_problem(r, 413, "payload_too_large")
    assert not any(p.is_file() for p in h.settings.blob_dir.rglob("*"))


def test_upload_without_file_field(harness):
    r = harness.client.post("/v1/uploads", files={"other": ("x", b"abc")})
    assert_problem(r, 400, "invalid_request")
    r = harness.client.post("/v1/uploads", content=b"raw", headers={"content-type": "application/octet-stream"})
    assert_problem(r, 415, "unsupported_media_type")


def test_path_traversal_filename_is_neutralised(harness):
    body = harness.upload_ok(CUBE_OBJ, "../../etc/pässwd.obj")
    assert body["filename"] == "pässwd.obj"
    assert np.all([".." not in str(p) for p in harness.settings.blob_dir.rglob("*")])
