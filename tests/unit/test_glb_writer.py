"""glb_writer: validator-clean output for every writer path, exact weight packing, and a pygltflib round trip that
poses the read-back file from its own node TRS + inverse bind matrices."""
from __future__ import annotations

import io
import os

import numpy as np
import pygltflib as gl
import pytest
import torch
import trimesh
from PIL import Image
from trimesh.visual.material import MultiMaterial, PBRMaterial

from services.assets.glb_writer import encode_glb, pack_influences, unpack_influences, write_glb
from services.assets.gltf_reader import read_skinned, skinning_to_motion
from services.assets.gltf_validator import assert_valid, summary, validate_many
from services.rig.kinematics import forward_kinematics, pose_vertices, quat_to_matrix, skinning_transforms
from services.rig.motion import Motion
from services.rig.rig import Rig
from tests.helpers_gltf import CLOWNFISH, FISH, ReadBack, accessor_data, fish, view_bytes


def random_quaternions(rng: np.random.Generator, shape: tuple[int, ...], max_angle: float) -> np.ndarray:
    """(*shape, 4) xyzw rotations about random axes by angles up to max_angle."""
    axis = rng.normal(size=shape + (3,))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(-max_angle, max_angle, size=shape + (1,))
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=-1)


def random_motion(rig: Rig, frames: int = 9, fps: float = 10.0, seed: int = 0) -> Motion:
    rng = np.random.default_rng(seed)
    extent = float(np.ptp(rig.joints, axis=0).max())
    q = random_quaternions(rng, (frames, rig.num_joints), 0.8)
    q[0] = [0, 0, 0, 1]
    disp = rng.normal(scale=0.2 * extent, size=(frames, 3))
    disp[0] = 0
    return Motion(q, disp, fps, name="random")


def chain_mesh(joints: int = 6, sections: int = 16) -> tuple[trimesh.Trimesh, Rig]:
    """An untextured cylinder along +Y with a chain of joints and smooth dense weights (every joint nonzero)."""
    mesh = trimesh.creation.cylinder(radius=0.1, height=1.0, sections=sections, segment=[[0, 0, 0], [0, 1, 0]])
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    pos = np.stack([np.zeros(joints), np.linspace(0, 1, joints), np.zeros(joints)], axis=1)
    d2 = ((mesh.vertices[:, None, :] - pos[None]) ** 2).sum(-1)
    w = np.exp(-d2 / 0.02)
    w /= w.sum(1, keepdims=True)
    return mesh, Rig(pos, np.arange(joints) - 1, [f"bone{j}" for j in range(joints)], w).validate(len(mesh.vertices))


def star_rig(mesh: trimesh.Trimesh, joints: int, seed: int = 1) -> Rig:
    """A root with ``joints - 1`` children scattered over the mesh; every vertex weighted to its 6 nearest."""
    rng = np.random.default_rng(seed)
    v = np.asarray(mesh.vertices)
    pos = np.concatenate([v.mean(0, keepdims=True), v[rng.choice(len(v), joints - 1, replace=False)]])
    d = np.linalg.norm(v[:, None] - pos[None], axis=-1)
    w = np.zeros_like(d)
    near = np.argsort(d, axis=1)[:, :6]
    np.put_along_axis(w, near, 1.0 / (1e-3 + np.take_along_axis(d, near, 1)), axis=1)
    w /= w.sum(1, keepdims=True)
    return Rig(pos, [-1] + [0] * (joints - 1), [f"j{j}" for j in range(joints)], w).validate(len(v))


def multi_material_mesh() -> tuple[trimesh.Trimesh, Rig]:
    mesh, rig = chain_mesh()
    red = PBRMaterial(name="red", baseColorFactor=[200, 10, 10, 255], metallicFactor=0.2, roughnessFactor=0.6)
    blue = PBRMaterial(name="blue", baseColorFactor=[10, 10, 200, 255], metallicFactor=0.0, roughnessFactor=0.9)
    top = mesh.triangles_center[:, 1] > 0.5
    mesh.visual = trimesh.visual.TextureVisuals(material=MultiMaterial([red, blue]), face_materials=top.astype(int))
    return mesh, rig


def coloured_mesh() -> tuple[trimesh.Trimesh, Rig]:
    mesh, rig = chain_mesh()
    colours = np.concatenate([(mesh.vertices * 200 + 40).clip(0, 255), np.full((len(mesh.vertices), 1), 255)], 1)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colours.astype(np.uint8))
    return mesh, rig


def wide_meshes() -> list[tuple[trimesh.Trimesh, Rig]]:
    """A 70 225-vertex grid with 3 joints (32-bit indices) and a small sphere with 300 joints (16-bit joints)."""
    n = 265
    x, z = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    grid_v = np.stack([x.ravel(), np.zeros(n * n), z.ravel()], 1)
    cell = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]).ravel()
    grid_f = np.concatenate([np.stack([cell, cell + n, cell + 1], 1), np.stack([cell + 1, cell + n, cell + n + 1], 1)])
    grid = trimesh.Trimesh(grid_v, grid_f, process=False)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    sphere = trimesh.Trimesh(sphere.vertices, sphere.faces, process=False)
    return [(grid, star_rig(grid, 3)), (sphere, star_rig(sphere, 300))]


FISH_MESH, FISH_RIG = fish()
FISH_MOTION = random_motion(FISH_RIG)
CHAIN_MESH, CHAIN_RIG = chain_mesh()

# name -> (mesh, rig, motion, influences, weight_format)
CASES = {
    "fish_rigged": (FISH_MESH, FISH_RIG, None, 4, "uint16"),
    "fish_animated": (FISH_MESH, FISH_RIG, FISH_MOTION, 4, "uint16"),
    "fish_animated_8_uint8": (FISH_MESH, FISH_RIG, FISH_MOTION, 8, "uint8"),
    "fish_animated_float": (FISH_MESH, FISH_RIG, FISH_MOTION, 4, "float"),
    "no_uv_animated": (CHAIN_MESH, CHAIN_RIG, random_motion(CHAIN_RIG, seed=3), 4, "uint16"),
    "no_uv_8_float": (CHAIN_MESH, CHAIN_RIG, None, 8, "float"),
    "vertex_colours": (*coloured_mesh(), None, 4, "uint8"),
    "multi_material": (*multi_material_mesh(), None, 4, "uint16"),
    "single_frame": (CHAIN_MESH, CHAIN_RIG, random_motion(CHAIN_RIG, frames=1), 4, "uint16"),
}


@pytest.fixture(scope="module")
def written() -> dict[str, tuple[bytes, dict]]:
    return {name: encode_glb(mesh, rig, motion, k, fmt) for name, (mesh, rig, motion, k, fmt) in CASES.items()}


@pytest.fixture(scope="module")
def reports(written) -> dict[str, dict]:
    names = list(written)
    return dict(zip(names, validate_many([written[n][0] for n in names])))


@pytest.mark.parametrize("name", list(CASES))
def test_validator_clean(name, reports):
    assert_valid(reports[name], max_warnings=0)
    assert summary(reports[name])["infos"] == 0


def test_wide_index_types_validate():
    (grid, grid_rig), (sphere, sphere_rig) = wide_meshes()
    grid_glb, grid_info = encode_glb(grid, grid_rig, random_motion(grid_rig, frames=3))
    sphere_glb, sphere_info = encode_glb(sphere, sphere_rig, random_motion(sphere_rig, frames=3))
    for report in validate_many([grid_glb, sphere_glb]):
        assert_valid(report, max_warnings=0)
    g = ReadBack.load(grid_glb).gltf
    assert grid_info["vertices"] > 65535 and g.accessors[g.meshes[0].primitives[0].indices].componentType == 5125
    g = ReadBack.load(sphere_glb).gltf
    joints_acc = g.accessors[g.meshes[0].primitives[0].attributes.JOINTS_0]
    assert sphere_info["joints"] == 300 and joints_acc.componentType == 5123


@pytest.mark.parametrize("fmt", ["uint8", "uint16", "float"])
@pytest.mark.parametrize("k", [1, 3, 4, 6, 8])
def test_pack_influences_exact(fmt, k):
    rng = np.random.default_rng(k)
    W = rng.random((400, 13)) ** 6
    W[:50] = 0
    W[np.arange(50), rng.integers(0, 13, 50)] = 1.0  # single-joint rows
    W /= W.sum(1, keepdims=True)
    joints, weights = pack_influences(W, k, fmt)
    slots = 4 * -(-k // 4)
    assert joints.shape == weights.shape == (400, slots)
    if fmt == "float":
        assert weights.dtype == np.float32
        assert np.abs(weights.astype(np.float64).sum(1) - 1).max() <= 1e-7
    else:
        scale = 255 if fmt == "uint8" else 65535
        assert weights.dtype == (np.uint8 if fmt == "uint8" else np.uint16)
        assert (weights.astype(np.int64).sum(1) == scale).all()
    assert (joints[weights == 0] == 0).all()
    assert (weights[:, k:] == 0).all()
    for row_j, row_w in zip(joints, weights):
        used = row_j[row_w > 0]
        assert len(set(used.tolist())) == len(used)
    # the kept joints are each row's largest weights, and what was written is close to their renormalised values
    top = np.sort(np.argsort(-W, 1)[:, :k], 1)
    dense = unpack_influences(joints, weights, 13)
    kept = np.take_along_axis(W, top, 1)
    expected = np.zeros_like(W)
    np.put_along_axis(expected, top, kept / kept.sum(1, keepdims=True), 1)
    tol = {"uint8": 1 / 255, "uint16": 1 / 65535, "float": 1e-7}[fmt]
    assert np.abs(dense - expected).max() <= tol
    assert (dense[:50].max(1) == 1).all()


def test_pack_influences_rejects_bad_arguments():
    W = np.full((3, 2), 0.5)
    for k in (0, 9):
        with pytest.raises(ValueError, match="influences"):
            pack_influences(W, k)
    with pytest.raises(ValueError, match="weight_format"):
        pack_influences(W, 4, "uint32")


@pytest.mark.parametrize("name", [n for n in CASES if n != "single_frame"])
def test_round_trip_skeleton_and_weights(name, written):
    mesh, rig, motion, k, fmt = CASES[name]
    data, info = written[name]
    rb = ReadBack.load(data)
    assert rb.names == rig.names
    assert rb.parents.tolist() == rig.parents.tolist()
    np.testing.assert_allclose(rb.translation, rig.local_offsets(), atol=1e-7)
    assert (rb.rotation == [0, 0, 0, 1]).all() and (rb.scale == 1).all()
    np.testing.assert_allclose(rb.positions, mesh.vertices, atol=1e-7)
    np.testing.assert_array_equal(np.sort(rb.faces, 0), np.sort(np.asarray(mesh.faces), 0))
    # the weights are the rig's up to top-k truncation and quantisation, and the summary says by how much
    joints, weights = pack_influences(rig.weights, k, fmt)
    np.testing.assert_allclose(rb.weights, unpack_influences(joints, weights, rig.num_joints), atol=1e-12)
    assert info["max_weight_error"] == pytest.approx(np.abs(rb.weights - rig.weights).max(), abs=1e-6)
    dropped = 1 - np.sort(rig.weights, 1)[:, ::-1][:, :k].sum(1)
    step = {"uint8": 1 / 255, "uint16": 1 / 65535, "float": 1e-7}[fmt]
    assert info["max_weight_error"] <= dropped.max() + step + 1e-7
    # the glTF scene graph: mesh node at a scene root with no transform, joint root the other scene root
    g = rb.gltf
    mesh_node = next(i for i, n in enumerate(g.nodes) if n.skin is not None)
    n = g.nodes[mesh_node]
    assert n.translation is None and n.rotation is None and n.scale is None and n.matrix is None
    assert set(g.scenes[g.scene].nodes) == {mesh_node, rb.joint_nodes[0]}
    assert g.skins[0].skeleton == rb.joint_nodes[0]
    np.testing.assert_allclose(rb.ibm[:, 3], np.tile([0, 0, 0, 1], (rig.num_joints, 1)))
    # the inverse bind matrices undo the rest pose the node TRS describe
    np.testing.assert_allclose(rb.skin_vertices(), rb.positions, atol=1e-6 * float(np.ptp(mesh.vertices, 0).max()))


def _rig_pose(rig: Rig, weights: np.ndarray, vertices: np.ndarray, q: np.ndarray, disp: np.ndarray) -> np.ndarray:
    posed, _ = pose_vertices(
        torch.as_tensor(vertices, dtype=torch.float64),
        torch.as_tensor(weights, dtype=torch.float64),
        torch.as_tensor(rig.joints, dtype=torch.float64),
        rig.parents.tolist(),
        torch.as_tensor(q, dtype=torch.float64),
        torch.as_tensor(disp, dtype=torch.float64),
    )
    return posed.numpy()


@pytest.mark.parametrize("name", ["fish_rigged", "fish_animated_8_uint8", "no_uv_8_float", "multi_material"])
def test_round_trip_random_pose_deforms_the_same(name, written):
    """A random pose applied through the read-back file's TRS + IBMs equals services.rig.kinematics on the Rig."""
    mesh, rig, _, k, fmt = CASES[name]
    rb = ReadBack.load(written[name][0])
    rng = np.random.default_rng(7)
    q = random_quaternions(rng, (rig.num_joints,), 1.0)
    disp = rng.normal(scale=0.3, size=3) * float(np.ptp(mesh.vertices, axis=0).max())
    trans = rb.translation.copy()
    trans[0] += disp
    theirs = rb.skin_vertices(q, trans)
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    # same weights as written: exact up to float32 storage of positions and offsets
    ours = _rig_pose(rig, rb.weights, mesh.vertices, q, disp)
    assert np.abs(theirs - ours).max() <= 1e-5 * extent
    # the Rig's own dense weights: each vertex off by at most half its L1 weight error times the spread of the
    # joints' transforms of it (bounded here by 4 mesh extents)
    ours_dense = _rig_pose(rig, rig.weights, mesh.vertices, q, disp)
    l1 = np.abs(rb.weights - rig.weights).sum(1)
    assert (np.linalg.norm(ours - ours_dense, axis=1) <= 2 * l1 * extent + 1e-9).all()


@pytest.mark.parametrize("name", ["fish_animated", "no_uv_animated", "single_frame"])
def test_round_trip_animation(name, written):
    mesh, rig, motion, _, _ = CASES[name]
    rb = ReadBack.load(written[name][0])
    times, rot, trans = rb.keyframes()
    np.testing.assert_allclose(times, np.arange(motion.num_frames) / motion.fps, atol=1e-6)
    assert times[0] == 0 and (np.diff(times) > 0).all()
    acc = rb.gltf.accessors[rb.gltf.animations[0].samplers[0].input]
    assert acc.min == [0.0] and acc.max == [pytest.approx(times[-1])]
    assert rb.gltf.animations[0].name == motion.name
    channels = rb.gltf.animations[0].channels
    assert sorted((c.target.node, c.target.path) for c in channels) == sorted(
        [(n, "rotation") for n in rb.joint_nodes] + [(rb.joint_nodes[0], "translation")]
    )
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-6)
    same = np.abs(np.sum(rot * motion.rotations, axis=-1))  # q and -q are the same rotation
    np.testing.assert_allclose(same, 1.0, atol=1e-6)
    if motion.num_frames > 1:
        assert (np.sum(rot[1:] * rot[:-1], axis=-1) >= 0).all()  # short-way keys
    np.testing.assert_allclose(trans[:, 0], rig.joints[0] + motion.root_translation, atol=1e-6)
    np.testing.assert_allclose(trans[:, 1:], np.repeat(rig.local_offsets()[None, 1:], motion.num_frames, 0), atol=1e-7)
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    for t in {0, motion.num_frames // 2, motion.num_frames - 1}:
        ours = _rig_pose(rig, rb.weights, mesh.vertices, motion.rotations[t], motion.root_translation[t])
        assert np.abs(rb.skin_vertices(rot[t], trans[t]) - ours).max() <= 1e-5 * extent


def test_textured_fish_keeps_uvs_texture_and_normals(written):
    g = ReadBack.load(written["fish_rigged"][0]).gltf
    prim = g.meshes[0].primitives[0]
    uv = accessor_data(g, prim.attributes.TEXCOORD_0)
    np.testing.assert_allclose(uv[:, 0], FISH_MESH.visual.uv[:, 0], atol=1e-7)
    np.testing.assert_allclose(uv[:, 1], 1 - FISH_MESH.visual.uv[:, 1], atol=1e-7)
    normals = accessor_data(g, prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-6)
    np.testing.assert_allclose(normals, FISH_MESH.vertex_normals, atol=1e-5)
    pos = g.accessors[prim.attributes.POSITION]
    values = accessor_data(g, prim.attributes.POSITION)
    assert pos.min == values.min(0).tolist() and pos.max == values.max(0).tolist()
    material = g.materials[prim.material]
    assert material.name == "fish_texture" and material.pbrMetallicRoughness.metallicFactor == 0
    image = g.images[g.textures[material.pbrMetallicRoughness.baseColorTexture.index].source]
    assert image.mimeType == "image/png" and image.uri is None
    decoded = np.asarray(Image.open(io.BytesIO(view_bytes(g, image.bufferView))).convert("RGB"))
    np.testing.assert_array_equal(decoded, np.asarray(Image.open(FISH / "fish_texture.png").convert("RGB")))


def test_glb_layout_is_aligned(written):
    for data, _ in written.values():
        assert len(data) % 4 == 0 and int.from_bytes(data[8:12], "little") == len(data)
        g = ReadBack.load(data).gltf
        assert all(v.byteOffset % 4 == 0 for v in g.bufferViews)
        assert all(v.byteStride is None for v in g.bufferViews)
        assert g.buffers[0].byteLength == len(g.binary_blob())


def test_untextured_mesh_gets_plain_material(written):
    g = ReadBack.load(written["no_uv_animated"][0]).gltf
    attrs = g.meshes[0].primitives[0].attributes
    assert attrs.TEXCOORD_0 is None and attrs.COLOR_0 is None and not g.images and not g.textures
    pbr = g.materials[0].pbrMetallicRoughness
    assert pbr.metallicFactor == 0 and pbr.baseColorTexture is None


def test_vertex_colours_kept(written):
    mesh = CASES["vertex_colours"][0]
    g = ReadBack.load(written["vertex_colours"][0]).gltf
    acc = g.meshes[0].primitives[0].attributes.COLOR_0
    assert g.accessors[acc].normalized
    np.testing.assert_array_equal(accessor_data(g, acc), mesh.visual.vertex_colors)


def test_multi_material_primitives_share_vertices(written):
    mesh = CASES["multi_material"][0]
    g = ReadBack.load(written["multi_material"][0]).gltf
    prims = g.meshes[0].primitives
    assert len(prims) == 2
    assert prims[0].attributes.POSITION == prims[1].attributes.POSITION
    assert [g.materials[p.material].name for p in prims] == ["red", "blue"]
    pbr = g.materials[prims[0].material].pbrMetallicRoughness
    assert pbr.baseColorFactor == pytest.approx([200 / 255, 10 / 255, 10 / 255, 1.0])
    assert pbr.metallicFactor == pytest.approx(0.2)
    top = mesh.triangles_center[:, 1] > 0.5
    np.testing.assert_array_equal(accessor_data(g, prims[1].indices).reshape(-1, 3), mesh.faces[top])


def test_jpeg_texture_stays_jpeg():
    mesh, rig = chain_mesh()
    buf = io.BytesIO()
    Image.fromarray(np.full((8, 8, 3), 120, np.uint8)).save(buf, format="JPEG")
    image = Image.open(io.BytesIO(buf.getvalue()))
    uv = np.stack([mesh.vertices[:, 0] + 0.5, mesh.vertices[:, 1]], 1)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    data, info = encode_glb(mesh, rig)
    g = ReadBack.load(data).gltf
    assert [i.mimeType for i in g.images] == ["image/jpeg"] and info["textures"] == 1
    assert_valid(validate_many([data])[0], max_warnings=0)


def test_write_to_path_is_atomic(tmp_path):
    path = tmp_path / "out.glb"
    info = write_glb(CHAIN_MESH, CHAIN_RIG, path)
    assert path.read_bytes()[:4] == b"glTF" and info["path"] == str(path) and info["bytes"] == path.stat().st_size
    assert oct(path.stat().st_mode & 0o777) == "0o644"
    before = path.read_bytes()
    broken = Rig(CHAIN_RIG.joints, CHAIN_RIG.parents, CHAIN_RIG.names, CHAIN_RIG.weights[:-1])
    with pytest.raises(ValueError):
        write_glb(CHAIN_MESH, broken, path)
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["out.glb"]
    buf = io.BytesIO()
    write_glb(CHAIN_MESH, CHAIN_RIG, buf)
    assert buf.getvalue() == before


def test_extras_are_the_assets_and_validate():
    made_by = {"puppeteer3d": {"skeleton": {"method": "geometric"},
                               "skin": {"method": "model", "checkpoint": "skin-v1"}}}
    data, _ = encode_glb(CHAIN_MESH, CHAIN_RIG, extras=made_by)
    assert gl.GLTF2.load_from_bytes(data).asset.extras == made_by
    assert_valid(validate_many([data])[0], max_warnings=0)
    assert not gl.GLTF2.load_from_bytes(encode_glb(CHAIN_MESH, CHAIN_RIG)[0]).asset.extras
    # read back with the rig, so what animates it can pass them on
    assert read_skinned(data, load_clips=False).extras == made_by
    assert read_skinned(encode_glb(CHAIN_MESH, CHAIN_RIG)[0], load_clips=False).extras == {}


def test_rejects_rig_without_weights_or_mismatched_motion():
    no_weights = Rig(CHAIN_RIG.joints, CHAIN_RIG.parents, CHAIN_RIG.names)
    with pytest.raises(ValueError, match="no skin weights"):
        encode_glb(CHAIN_MESH, no_weights)
    with pytest.raises(ValueError, match="joints"):
        encode_glb(CHAIN_MESH, CHAIN_RIG, Motion.rest(3, CHAIN_RIG.num_joints + 1, 10.0))


def test_artist_clip_round_trips_through_gltf_reader():
    """Quaternius's Clownfish read by gltf_reader, written back with its first clip, reads back as the same rig,
    and the clip it reads back is the Motion's forward kinematics."""
    src = read_skinned(CLOWNFISH, fps=30.0)
    motion = skinning_to_motion(src.clips[0].skinning, src.rig, 30.0, src.clips[0].name)
    data, _ = encode_glb(src.mesh, src.rig, motion)
    assert_valid(validate_many([data])[0], max_warnings=0)
    back = read_skinned(data, fps=30.0)
    assert back.rig.names == src.rig.names and back.rig.parents.tolist() == src.rig.parents.tolist()
    np.testing.assert_allclose(back.rig.joints, src.rig.joints, atol=1e-6)
    np.testing.assert_allclose(back.mesh.vertices, src.mesh.vertices, atol=1e-6)
    assert np.abs(back.rig.weights - src.rig.weights).max() <= 1 / 65535 + 1e-6  # at most 4 influences there
    joints = torch.as_tensor(src.rig.joints, dtype=torch.float64)
    grot, gpos = forward_kinematics(
        joints, src.rig.parents.tolist(), quat_to_matrix(torch.as_tensor(motion.rotations, dtype=torch.float64)),
        torch.as_tensor(motion.root_translation, dtype=torch.float64),
    )
    R, t = skinning_transforms(joints, grot, gpos)
    S = back.clips[0].skinning
    assert back.clips[0].name == motion.name and S.shape[0] == motion.num_frames
    np.testing.assert_allclose(S[..., :3, :3], R.numpy(), atol=1e-5)
    np.testing.assert_allclose(S[..., :3, 3], t.numpy(), atol=1e-5 * float(np.ptp(src.rig.joints, 0).max()))


def test_multi_material_files_round_trip_with_their_rig():
    """A file of four primitives (two base colours, a texture, vertex colours) and Quaternius's four-material
    Clownfish, read and written back with a rig: the same looks per primitive, the same triangles under each, UVs
    only where a texture samples them, and a clean validator report."""
    from trimesh.visual.material import MultiMaterial as Multi

    from services.assets.gltf_reader import read_mesh
    from services.assets.mesh_io import count_elements
    from tests.helpers_gltf import load_gltf, multi_material_glb, primitive_looks

    source = multi_material_glb()
    mesh = read_mesh(source)
    rig = star_rig(mesh, 3)
    data, info = encode_glb(mesh, rig)
    assert (info["materials"], info["primitives"], info["textures"]) == (4, 4, 1)
    out = load_gltf(data)
    assert primitive_looks(out) == primitive_looks(load_gltf(source))
    positions = accessor_data(out, out.meshes[0].primitives[0].attributes.POSITION)
    for prim, look in zip(out.meshes[0].primitives, primitive_looks(out, sort=False)):
        faces = accessor_data(out, prim.indices).reshape(-1, 3)
        quad = int(round((positions[faces][..., 0].mean() - 0.5) / 1.5))
        assert look == primitive_looks(load_gltf(source), sort=False)[quad]
        assert (prim.attributes.TEXCOORD_0 is not None) == (look[1] is not None)
    assert count_elements(data, "glb") == (16, 8)  # the primitives share their vertices
    back = read_skinned(data, load_clips=False)  # and read back once, with their materials
    assert isinstance(back.mesh.visual.material, Multi) and len(back.mesh.visual.material.materials) == 4
    np.testing.assert_allclose(back.mesh.vertices, mesh.vertices, atol=1e-6)

    fish_src = read_skinned(CLOWNFISH, load_clips=False)
    fish_data, fish_info = encode_glb(fish_src.mesh, fish_src.rig)
    assert fish_info["materials"] == fish_info["primitives"] == 4
    want, got = primitive_looks(load_gltf(CLOWNFISH), 4), primitive_looks(load_gltf(fish_data), 4)
    assert [(t, n) for _, t, n in got] == [(t, n) for _, t, n in want]  # no texture, same triangle counts
    np.testing.assert_allclose([c for c, _, _ in got], [c for c, _, _ in want], atol=0.5 / 255 + 1e-6)  # uint8

    for report in validate_many([data, fish_data]):
        assert_valid(report, max_warnings=0)
        assert summary(report)["infos"] == 0
