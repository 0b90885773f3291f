"""load_mesh / sniff_format: every format, content sniffing, limits, and every broken input as an AssetError."""
from __future__ import annotations

import json
import struct
import time

import numpy as np
import pytest
import trimesh

from services.assets.errors import AssetError
from services.assets.gltf_reader import read_skinned
from services.assets.inspect import inspect_file
from services.assets.mesh_io import count_elements, load_mesh, sniff_format

BOX = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
TRIANGLE_OBJ = b"# a comment\nmtllib none.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def two_box_scene() -> trimesh.Scene:
    scene = trimesh.Scene()
    scene.add_geometry(BOX, transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    scene.add_geometry(BOX.copy(), transform=trimesh.transformations.scale_matrix(2.0))
    return scene


def code_of(source, **kwargs) -> str:
    with pytest.raises(AssetError) as err:
        load_mesh(source, **kwargs)
    assert str(err.value)  # every error names its problem
    return err.value.code


@pytest.mark.parametrize("data, fmt", [
    (BOX.export(file_type="glb"), "glb"),
    (b' \n{"asset": {"version": "2.0"}, "meshes": []}', "gltf"),
    (BOX.export(file_type="obj").encode(), "obj"),
    (TRIANGLE_OBJ, "obj"),
    (BOX.export(file_type="ply"), "ply"),
    (BOX.export(file_type="ply", encoding="ascii"), "ply"),
    (BOX.export(file_type="stl"), "stl"),
    (BOX.export(file_type="stl_ascii").encode(), "stl"),
    (b"", None),
    (b"hello world\n", None),
    (b"\x00\x01garbage" * 20, None),
    (b'{"not": "gltf"}', None),
])
def test_sniff_format(data, fmt):
    assert sniff_format(data) == fmt


def test_obj_with_mtl_and_texture(fixtures_dir):
    mesh = load_mesh(fixtures_dir / "fish" / "mesh.obj")
    assert mesh.vertices.shape == (1146, 3) and mesh.faces.shape == (1664, 3)
    assert mesh.visual.uv.shape == (1146, 2)
    assert mesh.visual.material.image.size == (256, 256)
    assert mesh.metadata["file_type"] == "obj"


def test_obj_vertex_order_is_kept_on_request(fixtures_dir):
    path = fixtures_dir / "deer" / "mesh.obj"
    raw = np.array([line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")], float)
    split = load_mesh(path)
    kept = load_mesh(path, keep_vertex_order=True)
    assert len(split.vertices) > len(raw)  # positions with several UVs are split for correct texturing
    np.testing.assert_array_equal(kept.vertices, raw)
    assert kept.visual.uv.shape == (len(raw), 2)


def test_glb_from_path_and_bytes_matches_the_skinned_reader(fixtures_dir):
    path = fixtures_dir / "quaternius" / "Clownfish.glb"
    mesh = load_mesh(path)
    np.testing.assert_array_equal(load_mesh(path.read_bytes()).vertices, mesh.vertices)
    # one skin bound in its default pose: the static mesh is the skinned reader's bind-pose mesh
    np.testing.assert_allclose(read_skinned(path).mesh.vertices, mesh.vertices, atol=1e-9)


def test_draco_glb_with_texture(fixtures_dir):
    mesh = load_mesh(fixtures_dir / "quaternius" / "Mech_FinnTheFrog-transformed.glb")
    assert mesh.vertices.shape == (6269, 3) and mesh.faces.shape == (5846, 3)
    assert mesh.visual.uv is not None and mesh.visual.material.baseColorTexture is not None


def test_scene_meshes_are_merged_with_their_transforms():
    mesh = load_mesh(two_box_scene().export(file_type="glb"))
    assert len(mesh.vertices) == 16
    np.testing.assert_allclose(mesh.bounds, [[-1, -2, -3], [5.5, 2, 3]])


def test_gltf_with_external_buffers(tmp_path):
    for name, blob in two_box_scene().export(file_type="gltf").items():
        (tmp_path / name).write_bytes(blob)
    mesh = load_mesh(tmp_path / "model.gltf")
    np.testing.assert_allclose(mesh.bounds, [[-1, -2, -3], [5.5, 2, 3]])
    assert code_of((tmp_path / "model.gltf").read_bytes()) == "glb_unsupported"  # no folder to resolve from
    header = json.loads((tmp_path / "model.gltf").read_text())
    header["buffers"][0]["uri"] = "../outside.bin"
    (tmp_path / "escape.gltf").write_text(json.dumps(header))
    assert code_of(tmp_path / "escape.gltf") == "glb_unsupported"


@pytest.mark.parametrize("file_type", ["ply", "stl", "stl_ascii"])
def test_ply_and_stl(file_type):
    data = BOX.export(file_type=file_type)
    mesh = load_mesh(data.encode() if isinstance(data, str) else data)
    assert len(mesh.faces) == 12
    np.testing.assert_allclose(mesh.bounds, BOX.bounds)


def test_format_comes_from_content_not_name(tmp_path):
    (tmp_path / "model.stl").write_bytes(TRIANGLE_OBJ)
    assert load_mesh(tmp_path / "model.stl").metadata["file_type"] == "obj"


def test_declared_type_is_checked_against_content():
    assert code_of(TRIANGLE_OBJ, file_type="stl") == "format_mismatch"
    assert code_of(TRIANGLE_OBJ, file_type="fbx") == "unsupported_format"
    assert len(load_mesh(BOX.export(file_type="glb"), file_type=".gltf").faces) == 12  # one family
    assert code_of(b"hello\n", file_type="obj") == "mesh_empty"  # unsniffable content is parsed as declared


def test_limits_reject_before_parsing():
    big = b"v 0 0 0\n" * 200_000 + b"f 1 2 3\n"
    start = time.perf_counter()
    assert code_of(big, max_vertices=100_000) == "mesh_too_large"
    assert time.perf_counter() - start < 0.5
    assert count_elements(big, "obj") == (200_000, 1)
    glb = two_box_scene().export(file_type="glb")
    assert count_elements(glb, "glb") == (16, 24)
    assert code_of(glb, max_faces=20) == "mesh_too_large"
    assert len(load_mesh(glb, max_vertices=16, max_faces=24).faces) == 24


def test_empty_unreadable_and_non_finite(tmp_path):
    (tmp_path / "empty.obj").write_bytes(b"")
    assert code_of(tmp_path / "empty.obj") == "mesh_empty"
    assert code_of(b"") == "mesh_empty"
    assert code_of(tmp_path / "missing.obj") == "mesh_unreadable"
    assert code_of(b"hello world\n") == "unsupported_format"
    assert code_of(b"v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n") == "mesh_non_finite"
    assert code_of(b"v 0 0 inf\nv 1 0 0\nv 0 1 0\nf 1 2 3\n") == "mesh_non_finite"
    assert code_of(b"v 0 0 0\nv 1 0 0\n") == "mesh_empty"
    assert code_of(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n") == "mesh_unreadable"
    assert code_of(trimesh.PointCloud(np.random.rand(10, 3)).export(file_type="ply")) == "mesh_empty"
    assert code_of(BOX.export(file_type="ply")[:200]) == "mesh_unreadable"


def _glb_parts(data: bytes) -> tuple[dict, bytes]:
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + n]), data[28 + n:]


def test_broken_glb_files(pack_glb):
    glb = BOX.export(file_type="glb")
    header, binary = _glb_parts(glb)
    assert code_of(glb[:-40]) == "glb_corrupt"  # truncated
    assert code_of(glb[:16]) == "glb_corrupt"
    assert code_of(b"glTX" + glb[4:]) == "unsupported_format"  # wrong magic
    assert code_of(glb[:20] + b"{garbage" + glb[28:]) == "glb_corrupt"  # garbage JSON chunk
    assert code_of(pack_glb({"asset": {"version": "1.0"}}, binary)) == "glb_unsupported"
    assert code_of(pack_glb({"asset": {"version": "2.0"}})) == "mesh_empty"

    bad = json.loads(json.dumps(header))
    bad["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = 99
    assert code_of(pack_glb(bad, binary)) == "glb_index_out_of_range"
    bad = json.loads(json.dumps(header))
    bad["bufferViews"][0]["byteLength"] = 10 ** 6
    assert code_of(pack_glb(bad, binary)) == "glb_index_out_of_range"
    bad = json.loads(json.dumps(header))
    bad["nodes"][0]["children"] = [0]
    assert code_of(pack_glb(bad, binary)) == "glb_corrupt"

    position = header["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    view = header["bufferViews"][header["accessors"][position]["bufferView"]]
    nan = bytearray(binary)
    nan[view.get("byteOffset", 0):view.get("byteOffset", 0) + 4] = struct.pack("<f", float("nan"))
    assert code_of(pack_glb(header, bytes(nan))) == "mesh_non_finite"


def test_inspect_reports_contents_and_problems(fixtures_dir, tmp_path):
    info = inspect_file(fixtures_dir / "fish" / "mesh.obj")
    counts = [info[k] for k in ("format", "vertices", "faces", "materials", "textures")]
    assert counts == ["obj", 1146, 1664, 1, 1]
    assert info["problems"] == [] and info["joints"] == 0

    info = inspect_file(fixtures_dir / "quaternius" / "Mech_FinnTheFrog-transformed.glb")
    assert info["joints"] == 14 and len(info["clips"]) == 17 and info["textures"] == 1
    run = next(c for c in info["clips"] if c["name"] == "Run")
    assert run["frames"] == round(run["duration"] * 30) + 1
    assert any("translates or scales non-root joints" in p for p in info["problems"])
    assert any("common ancestor" in n for n in info["notes"])
    json.dumps(info)  # ready for the CLI

    (tmp_path / "junk.glb").write_bytes(b"glTF" + b"\0" * 30)
    info = inspect_file(tmp_path / "junk.glb")
    assert info["format"] == "glb" and info["problems"][0].startswith("glb_corrupt:")
    assert inspect_file(tmp_path / "missing.obj")["problems"][0].startswith("mesh_unreadable:")


def test_obj_and_glb_with_several_materials_keep_each(tmp_path):
    """An OBJ whose faces use two MTL materials, and a GLB of four primitives, load as one mesh with one material
    per part (a MultiMaterial), not trimesh's packed single material."""
    from trimesh.visual.material import MultiMaterial

    from tests.helpers_gltf import multi_material_glb

    (tmp_path / "two.mtl").write_text("newmtl red\nKd 0.9 0.1 0.1\nnewmtl blue\nKd 0.1 0.1 0.9\n")
    (tmp_path / "two.obj").write_text("mtllib two.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 0 0\nv 2 1 0\n"
                                      "usemtl red\nf 1 2 3\nf 2 4 3\nusemtl blue\nf 2 5 4\nf 5 6 4\n")
    mesh = load_mesh(tmp_path / "two.obj")
    material = mesh.visual.material
    assert isinstance(material, MultiMaterial) and len(mesh.faces) == 4
    colour = {m.name: m.diffuse[:3].tolist() for m in material.materials}
    assert colour == {"red": [230, 26, 26], "blue": [26, 26, 230]}
    fm = np.asarray(mesh.visual.face_materials)
    centres = mesh.triangles_center[:, 0]
    assert all(material.materials[i].name == ("blue" if x > 1 else "red") for i, x in zip(fm, centres))
    kept = load_mesh(tmp_path / "two.obj", keep_vertex_order=True)  # the OBJ's v list once, as RigNet indexes it
    np.testing.assert_array_equal(kept.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0, 0], [2, 1, 0]])
    assert sorted(map(sorted, kept.faces.tolist())) == [[0, 1, 2], [1, 2, 3], [1, 3, 4], [3, 4, 5]]
    assert isinstance(kept.visual.material, MultiMaterial) and len(kept.visual.material.materials) == 2
    info = inspect_file(tmp_path / "two.obj")
    assert (info["materials"], info["textures"]) == (2, 0)

    glb = tmp_path / "quads.glb"
    glb.write_bytes(multi_material_glb())
    mesh = load_mesh(glb)
    assert isinstance(mesh.visual.material, MultiMaterial) and len(mesh.visual.material.materials) == 4
    assert count_elements(glb.read_bytes(), "glb") == (16, 8)
    assert (inspect_file(glb)["materials"], inspect_file(glb)["textures"]) == (3, 1)


def test_merge_meshes_visual_policies():
    """Colour-only parts stay ColorVisuals, one shared material stays a plain TextureVisuals, vertices keep order."""
    from trimesh.visual.material import MultiMaterial, PBRMaterial

    from services.assets.visuals import merge_meshes

    def box(x: float, visual) -> trimesh.Trimesh:
        return trimesh.Trimesh(BOX.vertices + [x, 0, 0], BOX.faces, visual=visual, process=False)

    red, blue = np.array([200, 0, 0, 255], np.uint8), np.array([0, 0, 200, 255], np.uint8)
    coloured = merge_meshes([box(0, trimesh.visual.ColorVisuals(vertex_colors=np.tile(red, (8, 1)))),
                             box(3, trimesh.visual.ColorVisuals(vertex_colors=np.tile(blue, (8, 1))))])
    assert coloured.visual.kind == "vertex"
    np.testing.assert_array_equal(coloured.visual.vertex_colors, np.concatenate([np.tile(red, (8, 1)),
                                                                                 np.tile(blue, (8, 1))]))
    np.testing.assert_array_equal(coloured.vertices[8:], BOX.vertices + [3, 0, 0])
    shared = PBRMaterial(name="one", baseColorFactor=red)
    single = merge_meshes([box(0, trimesh.visual.TextureVisuals(material=shared)),
                           box(3, trimesh.visual.TextureVisuals(material=shared))])
    assert single.visual.material is shared and single.visual.uv is None
    mixed = merge_meshes([box(0, trimesh.visual.TextureVisuals(material=shared)), box(3, None)])
    assert isinstance(mixed.visual.material, MultiMaterial)
    assert mixed.visual.material.materials[1].baseColorFactor.tolist() == [255, 255, 255, 255]
    assert mixed.visual.face_materials.tolist() == [0] * 12 + [1] * 12
