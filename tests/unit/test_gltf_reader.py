"""read_skinned: bind-pose frames, merge/weight/root policies, clip sampling, the Motion conversion, broken files,
and the check on all 102 Quaternius models (skinning matrices vs Motion + forward kinematics)."""
from __future__ import annotations

import glob
import json
import struct

import numpy as np
import pygltflib
import pytest
import torch
from scipy.spatial.transform import Rotation

from services.assets.errors import AssetError
from services.assets.gltf_reader import motion_drift, read_skinned, skinning_to_motion
from services.rig.kinematics import linear_blend_skinning, pose_vertices
from services.rig.prune import prune_helper_joints


def trs(t=(0, 0, 0), r=(0, 0, 0, 1), s=(1, 1, 1)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(r).as_matrix() * np.asarray(s, float)
    m[:3, 3] = t
    return m


def file_lbs(asset, frames: np.ndarray, weights: np.ndarray | None = None, columns=slice(None)) -> np.ndarray:
    """(T, V, 3): the file's own skinning matrices applied to the bind-pose mesh."""
    S = torch.tensor(frames[:, columns])
    W = torch.tensor(asset.rig.weights if weights is None else weights, dtype=torch.float64)
    return linear_blend_skinning(torch.tensor(asset.mesh.vertices), W, S[..., :3, :3], S[..., :3, 3]).numpy()


def motion_lbs(rig, frames: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """(T, V, 3): the same frames as a Motion for ``rig``, posed by forward kinematics + LBS."""
    m = skinning_to_motion(frames, rig, fps=30)
    f64 = dict(dtype=torch.float64)
    posed, _ = pose_vertices(torch.tensor(vertices, **f64), torch.tensor(rig.weights, **f64),
                             torch.tensor(rig.joints, **f64), rig.parents.tolist(),
                             torch.tensor(m.rotations, **f64), torch.tensor(m.root_translation, **f64))
    return posed.numpy()


# ---------------------------------------------------------------------------------------------- synthetic file

Q30 = tuple(Rotation.from_euler("z", 30, degrees=True).as_quat())
Q_A = tuple(Rotation.from_euler("xy", [20, -35], degrees=True).as_quat())
Q_B = tuple(Rotation.from_euler("yz", [50, 10], degrees=True).as_quat())
ARM_T = np.array([[0.0, 0.0, 0.0], [0.2, 0.1, 0.0], [0.5, -0.1, 0.3]])  # Armature translation keys
ARM_IN = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])  # CUBICSPLINE in-tangents
ARM_OUT = np.array([[3.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.0]])
VERTS = np.array([[0, 0.5, 0], [0.3, 1.0, 0], [0, 1.5, 0.2], [0.2, 2.0, 0], [1, 1, 0], [0.5, 0.5, 0.5]], float)
JOINTS0 = np.array([[0, 1, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [2, 0, 0, 0], [1, 2, 0, 0]], np.uint8)
WEIGHTS0 = np.array([[0.5, 0.5, 0, 0], [0.2, 0.8, 0, 0], [np.nan, 1.0, 0, 0], [0, 0, 0, 0], [2, 0, 0, 0],
                     [0.3, 0.7, 0, 0]], np.float32)


class GlbBuilder:
    def __init__(self):
        self.header = {"asset": {"version": "2.0"}, "accessors": [], "bufferViews": [], "buffers": []}
        self.blob = b""

    def add(self, array, kind: str, component: int) -> int:
        data = np.ascontiguousarray(array, dtype={5126: "<f4", 5121: "u1", 5123: "<u2"}[component]).tobytes()
        self.header["bufferViews"].append({"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)})
        self.blob += data + b"\0" * (-len(data) % 4)
        count = len(array) if kind != "MAT4" else len(array) // 16
        self.header["accessors"].append({"bufferView": len(self.header["bufferViews"]) - 1, "componentType": component,
                                         "type": kind, "count": count})
        return len(self.header["accessors"]) - 1

    def glb(self, pack_glb) -> bytes:
        self.header["buffers"] = [{"byteLength": len(self.blob)}]
        return pack_glb(self.header, self.blob)


def synthetic_header(world_scale=(2.0, 1.0, 0.5)):
    """A scene with non-uniform scales, a bind pose unlike the default pose, two root joints under an armature,
    duplicate joint names, a skin listing a child first, NaN and all-zero weights, a rigid prop under a joint, a
    static prop outside the skeleton, and LINEAR / STEP / CUBICSPLINE keys. Returns (builder, bind, mesh world)."""
    b = GlbBuilder()
    nodes = [
        {"name": "World", "scale": list(world_scale), "children": [1, 5, 7]},
        {"name": "Armature", "rotation": list(Q30), "translation": [1.0, 0.0, 0.0], "children": [2, 4]},
        {"name": "bone", "translation": [0.0, 1.0, 0.0], "children": [3]},
        {"name": "bone", "translation": [0.0, 1.0, 0.0], "rotation": list(Q_A), "children": [6]},
        {"name": "tip", "translation": [1.0, 1.0, 0.0]},
        {"name": "Body", "mesh": 0, "skin": 0, "translation": [0.0, 0.0, 1.0], "scale": [1.0, 2.0, 1.0]},
        {"name": "Prop", "mesh": 1, "translation": [0.0, 0.3, 0.0]},
        {"name": "Static", "mesh": 1, "translation": [5.0, 0.0, 0.0]},
    ]
    b.header["nodes"] = nodes
    b.header["scenes"] = [{"nodes": [0]}]
    parents = {1: 0, 2: 1, 3: 2, 4: 1, 5: 0, 6: 3, 7: 0}

    def world(i, local):
        return local[i] if i == 0 else world(parents[i], local) @ local[i]

    default = {i: trs(n.get("translation", (0, 0, 0)), n.get("rotation", (0, 0, 0, 1)), n.get("scale", (1, 1, 1)))
               for i, n in enumerate(nodes)}
    bind_local = dict(default)
    bind_local[3] = trs((0, 1, 0), Q_B)  # the skin was bound with another elbow angle than the default pose
    bind = {j: world(j, bind_local) for j in (2, 3, 4)}
    mesh_world = world(5, default)
    skin_joints = [3, 2, 4]
    ibm = np.stack([np.linalg.inv(bind[j]) @ mesh_world for j in skin_joints])
    faces = np.array([[0, 1, 2], [1, 3, 2], [0, 4, 1], [0, 5, 4]], np.uint16).reshape(-1)
    b.header["meshes"] = [
        {"primitives": [{"attributes": {"POSITION": b.add(VERTS, "VEC3", 5126),
                                        "JOINTS_0": b.add(JOINTS0, "VEC4", 5121),
                                        "WEIGHTS_0": b.add(WEIGHTS0, "VEC4", 5126)},
                         "indices": b.add(faces, "SCALAR", 5123)}]},
        {"primitives": [{"attributes": {"POSITION": b.add(VERTS[:3] * 0.1, "VEC3", 5126)}}]},
    ]
    b.header["skins"] = [{"joints": skin_joints,
                          "inverseBindMatrices": b.add(ibm.transpose(0, 2, 1).reshape(-1), "MAT4", 5126)}]
    times = b.add(np.array([0.0, 1 / 24, 2 / 24]), "SCALAR", 5126)
    rot3 = np.stack([Rotation.from_euler("x", a, degrees=True).as_quat() for a in (0, 40, 90)])
    rot4 = np.stack([Rotation.from_euler("z", a, degrees=True).as_quat() for a in (0, -30, 10)])
    cubic = np.stack([ARM_IN, ARM_T, ARM_OUT], axis=1).reshape(-1, 3)
    b.header["animations"] = [{"name": "wave", "samplers": [
        {"input": times, "output": b.add(rot3, "VEC4", 5126)},
        {"input": times, "output": b.add(rot4, "VEC4", 5126), "interpolation": "STEP"},
        {"input": times, "output": b.add(cubic, "VEC3", 5126), "interpolation": "CUBICSPLINE"},
    ], "channels": [{"sampler": 0, "target": {"node": 3, "path": "rotation"}},
                    {"sampler": 1, "target": {"node": 4, "path": "rotation"}},
                    {"sampler": 2, "target": {"node": 1, "path": "translation"}}]}]
    return b, bind, mesh_world, default, world, rot3, rot4


def test_synthetic_bind_pose_policies_and_frames(pack_glb):
    b, bind, mesh_world, default, world, rot3, rot4 = synthetic_header()
    asset = read_skinned(b.glb(pack_glb), fps=48)
    rig = asset.rig
    assert rig.names == ["Armature", "bone", "tip", "bone_2"]  # common ancestor root, parents first, unique names
    assert asset.joint_nodes.tolist() == [1, 2, 4, 3] and rig.parents.tolist() == [-1, 0, 0, 1]
    arm_world = world(1, default)
    expected_joints = np.stack([arm_world[:3, 3], bind[2][:3, 3], bind[4][:3, 3], bind[3][:3, 3]])
    np.testing.assert_allclose(rig.joints, expected_joints, atol=1e-6)

    # rest mesh: M @ v for the skin, the rigid prop placed where its joint's bind pose carries it
    V = len(VERTS)
    np.testing.assert_allclose(asset.mesh.vertices[:V], VERTS @ mesh_world[:3, :3].T + mesh_world[:3, 3], atol=1e-6)
    prop = bind[3] @ np.linalg.inv(world(3, default)) @ world(6, default)
    np.testing.assert_allclose(asset.mesh.vertices[V:], VERTS[:3] * 0.1 @ prop[:3, :3].T + prop[:3, 3], atol=1e-6)
    assert asset.skipped_meshes == ["Static"]

    W = rig.weights
    np.testing.assert_allclose(W[2], [0, 0, 0, 1])  # NaN weight dropped, row renormalised
    np.testing.assert_allclose(W[3], [1, 0, 0, 0])  # no weight at all: bound to the root, with a note
    np.testing.assert_allclose(W[4], [0, 0, 1, 0])
    np.testing.assert_allclose(W[V:, 3], 1.0)  # rigid prop on its joint
    assert any("no skin weight" in n for n in asset.notes) and any("common ancestor" in n for n in asset.notes)

    # frames at key times match the glTF spec skinning with this test's own matrices
    (clip,) = asset.clips
    assert clip.num_frames == 5 and clip.name == "wave"
    ibm = {j: np.linalg.inv(bind[j]) @ mesh_world for j in (2, 3, 4)}
    for frame, key in ((0, 0), (2, 1), (4, 2)):
        local = dict(default)
        local[3] = trs((0, 1, 0), rot3[key])
        local[4] = trs((1, 1, 0), rot4[key])
        local[1] = trs(ARM_T[key], Q30)
        for j in (2, 3, 4):
            np.testing.assert_allclose(clip.skinning[frame, list(asset.joint_nodes).index(j)],
                                       world(j, local) @ ibm[j] @ np.linalg.inv(mesh_world), atol=1e-6)

    # between keys: LINEAR slerps, STEP holds, CUBICSPLINE follows the Hermite curve
    mid = clip.skinning[1]
    arm = mid[0] @ arm_world  # the Armature's animated world matrix
    local_arm = np.linalg.inv(default[0]) @ arm
    dt = 1 / 24
    hermite = 0.5 * ARM_T[0] + dt / 8 * ARM_OUT[0] + 0.5 * ARM_T[1] - dt / 8 * ARM_IN[1]
    np.testing.assert_allclose(local_arm[:3, 3], hermite, atol=1e-6)
    tip = np.linalg.inv(arm) @ mid[2] @ bind[4]  # the tip's animated local matrix
    np.testing.assert_allclose(Rotation.from_matrix(tip[:3, :3]).as_quat(), rot4[0], atol=1e-6)
    elbow = np.linalg.inv(mid[1] @ bind[2]) @ mid[3] @ bind[3]  # the elbow's animated local matrix
    half = Rotation.from_euler("x", 20, degrees=True).as_matrix()
    np.testing.assert_allclose(elbow[:3, :3], half, atol=1e-6)


def test_synthetic_motion_is_exact(pack_glb):
    """Only rotations and the root's translation move (under a uniform scale; a non-uniform one turns child
    rotations into shears that no Motion holds): the Motion reproduces the file's skinning exactly."""
    b, *_ = synthetic_header(world_scale=(2.0, 2.0, 2.0))
    asset = read_skinned(b.glb(pack_glb), fps=48)
    (clip,) = asset.clips
    posed = file_lbs(asset, clip.skinning)
    np.testing.assert_allclose(motion_lbs(asset.rig, clip.skinning, asset.mesh.vertices), posed, atol=1e-5)
    assert motion_drift(clip.skinning, asset.rig).max() < 1e-5


def test_translated_child_joint_is_reported_as_drift(pack_glb):
    b, *_ = synthetic_header()
    times = b.header["animations"][0]["samplers"][0]["input"]
    keys = b.add(np.array([[0, 1, 0], [0, 1.5, 0], [0, 2, 0]], float), "VEC3", 5126)
    b.header["animations"][0]["samplers"].append({"input": times, "output": keys})
    b.header["animations"][0]["channels"].append({"sampler": 3, "target": {"node": 3, "path": "translation"}})
    asset = read_skinned(b.glb(pack_glb))
    drift = motion_drift(asset.clips[0].skinning, asset.rig)
    assert drift[asset.rig.names.index("bone_2")] > 0.5 and drift[asset.rig.names.index("tip")] < 1e-5


# ---------------------------------------------------------------------------------------------- real files


def spec_posed(path, clip: int, time: float) -> np.ndarray:
    """Skinned vertices at a key time by the glTF spec (sum_k w_k G_jk IBM_jk v), read with pygltflib."""
    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()

    def acc(i):
        a, v = g.accessors[i], g.bufferViews[g.accessors[i].bufferView]
        dtype = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}[a.componentType]
        n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[a.type]
        assert v.byteStride in (None, 0, n * np.dtype(dtype).itemsize)
        return np.frombuffer(blob, dtype, a.count * n, (v.byteOffset or 0) + (a.byteOffset or 0)).reshape(a.count, n)

    pose = {i: [n.translation or [0, 0, 0], n.rotation or [0, 0, 0, 1], n.scale or [1, 1, 1]]
            for i, n in enumerate(g.nodes)}
    anim = g.animations[clip]
    for ch in anim.channels:
        sampler = anim.samplers[ch.sampler]
        times = acc(sampler.input)[:, 0]
        (k,) = np.nonzero(np.isclose(times, time, atol=1e-5))[0]
        pose[ch.target.node][["translation", "rotation", "scale"].index(ch.target.path)] = acc(sampler.output)[k]
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}

    def world(i):
        m = trs(*pose[i])
        return m if i not in parent else world(parent[i]) @ m

    out = []
    for n in g.nodes:
        if n.mesh is None or n.skin is None:
            continue
        skin = g.skins[n.skin]
        ibm = acc(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
        mats = np.stack([world(j) for j in skin.joints]) @ ibm
        for p in g.meshes[n.mesh].primitives:
            v = np.c_[acc(p.attributes.POSITION), np.ones(g.accessors[p.attributes.POSITION].count)]
            js, ws = acc(p.attributes.JOINTS_0), acc(p.attributes.WEIGHTS_0)
            out.append(np.einsum("vk,vkab,vb->va", ws, mats[js], v)[:, :3])
    return np.concatenate(out)


@pytest.mark.parametrize("name, clip", [("Clownfish.glb", 1), ("Lever.glb", 0), ("Enemy_2Legs_Gun.glb", 2)])
def test_frames_match_the_gltf_spec_at_key_times(fixtures_dir, name, clip):
    path = fixtures_dir / "quaternius" / name
    asset = read_skinned(path, fps=24)  # Quaternius keys sit on a 24 fps grid
    for frame in (0, 5):
        expected = spec_posed(path, clip, frame / 24)
        got = file_lbs(asset, asset.clips[clip].skinning[frame:frame + 1])[0]
        scale = np.linalg.norm(np.ptp(expected, axis=0))
        assert np.abs(got[:len(expected)] - expected).max() < 1e-5 * scale


def test_helper_bones_of_a_two_skin_file_are_pruned(fixtures_dir):
    asset = read_skinned(fixtures_dir / "quaternius" / "Enemy_2Legs_Gun.glb")
    pruned, kept = prune_helper_joints(asset.rig)
    assert {"PT.L", "PT.R"} <= set(asset.rig.names) - set(pruned.names)
    assert pruned.weights.shape == (len(asset.mesh.vertices), len(kept))


def test_second_skin_bound_in_another_pose_is_moved_into_the_main_bind_pose(pack_glb):
    b, bind, mesh_world, default, world, rot3, rot4 = synthetic_header(world_scale=(2.0, 2.0, 2.0))
    other = dict(bind)
    other[3] = world(3, default)  # this skin was bound at the default elbow angle
    ibm2 = np.stack([np.linalg.inv(other[j]) @ world(0, default) for j in (2, 3)])
    verts2 = np.array([[0, 1.2, 0], [0.2, 2.2, 0], [0.1, 2.4, 0.1]], float)
    b.header["nodes"][0]["children"].append(8)
    b.header["nodes"].append({"name": "Second", "mesh": 2, "skin": 1})
    b.header["skins"].append({"joints": [2, 3],
                              "inverseBindMatrices": b.add(ibm2.transpose(0, 2, 1).reshape(-1), "MAT4", 5126)})
    b.header["meshes"].append({"primitives": [{"attributes": {
        "POSITION": b.add(verts2, "VEC3", 5126),
        "JOINTS_0": b.add(np.array([[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]]), "VEC4", 5121),
        "WEIGHTS_0": b.add(np.array([[1, 0, 0, 0]] * 3, float), "VEC4", 5126)}}]})
    asset = read_skinned(b.glb(pack_glb), fps=48)
    assert any("moved into the main bind pose" in n for n in asset.notes)
    second = slice(len(VERTS), len(VERTS) + 3)
    v = np.c_[verts2, np.ones(3)]
    for frame, key in ((0, 0), (2, 1), (4, 2)):
        local = dict(default)
        local[3] = trs((0, 1, 0), rot3[key])
        local[4] = trs((1, 1, 0), rot4[key])
        local[1] = trs(ARM_T[key], Q30)
        mats = [world(2, local) @ ibm2[0], world(3, local) @ ibm2[1], world(3, local) @ ibm2[1]]
        expected = np.stack([m @ x for m, x in zip(mats, v)])[:, :3]
        got = file_lbs(asset, asset.clips[0].skinning[frame:frame + 1])[0, second]
        np.testing.assert_allclose(got, expected, atol=1e-6)


def test_draco_file_with_three_root_joints(fixtures_dir):
    asset = read_skinned(fixtures_dir / "quaternius" / "Mech_FinnTheFrog-transformed.glb")
    assert asset.rig.names[0] == "RobotArmature" and len(asset.mesh.vertices) == 6269
    assert asset.rig.weights[:, 0].max() == 0  # the added common ancestor carries no weight
    assert len(asset.clips) == 17
    still = read_skinned(fixtures_dir / "quaternius" / "Mech_FinnTheFrog-transformed.glb", load_clips=False)
    assert still.clips == [] and still.rig.names == asset.rig.names


def test_lever_motion_round_trip(fixtures_dir):
    asset = read_skinned(fixtures_dir / "quaternius" / "Lever.glb")
    for clip in asset.clips:
        posed = file_lbs(asset, clip.skinning)
        np.testing.assert_allclose(motion_lbs(asset.rig, clip.skinning, asset.mesh.vertices), posed, atol=1e-5)


# ---------------------------------------------------------------------------------------------- broken files


def lever_parts(fixtures_dir) -> tuple[bytes, dict, bytes]:
    data = (fixtures_dir / "quaternius" / "Lever.glb").read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    return data, json.loads(data[20:20 + n]), data[28 + n:]


def reader_code(data: bytes) -> str:
    with pytest.raises(AssetError) as err:
        read_skinned(data)
    return err.value.code


def test_broken_container_and_json(fixtures_dir):
    data, _, _ = lever_parts(fixtures_dir)
    assert reader_code(b"") == "mesh_empty"
    assert reader_code(data[: len(data) // 2]) == "glb_corrupt"
    assert reader_code(data[:10]) == "glb_corrupt"
    assert reader_code(b"glTX" + data[4:]) == "unsupported_format"
    assert reader_code(data[:20] + b"[[[ not json" + data[32:]) == "glb_corrupt"
    assert reader_code(data[:8] + struct.pack("<I", len(data) + 100) + data[12:]) == "glb_corrupt"


@pytest.mark.parametrize("edit, code", [
    (lambda h: h["skins"][0].__setitem__("inverseBindMatrices", 999), "glb_index_out_of_range"),
    (lambda h: h["skins"][0]["joints"].__setitem__(0, 999), "glb_index_out_of_range"),
    (lambda h: h["nodes"][h["skins"][0]["joints"][0]].__setitem__("children", [0]), "glb_corrupt"),
    (lambda h: h["animations"][0]["channels"][0].__setitem__("sampler", 99), "glb_index_out_of_range"),
    (lambda h: h["accessors"][0].__setitem__("count", 10 ** 7), "glb_index_out_of_range"),
    (lambda h: h["accessors"][0].__setitem__("componentType", 1), "glb_corrupt"),
    (lambda h: h["bufferViews"][0].__setitem__("buffer", 3), "glb_index_out_of_range"),
    (lambda h: h.__setitem__("extensionsRequired", ["EXT_meshopt_compression"]), "glb_unsupported"),
    (lambda h: [n.pop("skin", None) for n in h["nodes"]], "glb_no_skin"),
    (lambda h: h.__setitem__("nodes", "oops"), "glb_corrupt"),
])
def test_broken_references(fixtures_dir, pack_glb, edit, code):
    _, header, binary = lever_parts(fixtures_dir)
    edit(header)
    assert reader_code(pack_glb(header, binary)) == code


def test_broken_data(fixtures_dir, pack_glb):
    _, header, binary = lever_parts(fixtures_dir)
    prim = header["meshes"][0]["primitives"][0]

    def patch(accessor: int, values: bytes, at: int = 0) -> bytes:
        view = header["bufferViews"][header["accessors"][accessor]["bufferView"]]
        start = view.get("byteOffset", 0) + header["accessors"][accessor].get("byteOffset", 0) + at
        return binary[:start] + values + binary[start + len(values):]

    nan_position = patch(prim["attributes"]["POSITION"], struct.pack("<f", np.nan))
    assert reader_code(pack_glb(header, nan_position)) == "mesh_non_finite"
    bad_joint = patch(prim["attributes"]["JOINTS_0"], bytes([200]))
    assert reader_code(pack_glb(header, bad_joint)) == "glb_index_out_of_range"
    skin = header["skins"][0]["inverseBindMatrices"]
    assert reader_code(pack_glb(header, patch(skin, b"\0" * 64))) == "glb_corrupt"  # a singular bind matrix
    times = header["animations"][0]["samplers"][0]["input"]
    assert reader_code(pack_glb(header, patch(times, struct.pack("<ff", 5.0, 1.0)))) == "glb_corrupt"
    last = 4 * (header["accessors"][times]["count"] - 1)
    assert reader_code(pack_glb(header, patch(times, struct.pack("<f", 1e9), at=last))) == "glb_unsupported"


def test_random_corruption_raises_only_asset_errors(fixtures_dir, pack_glb):
    """Seeded byte flips and JSON edits of a real file: each read succeeds or raises AssetError, nothing else."""
    data, header, binary = lever_parts(fixtures_dir)
    rng = np.random.default_rng(0)
    junk = [None, -1, 0, 10 ** 9, 1.5, "x", [], {}, [0, 0, 0], True, 1e30]
    for case in range(120):
        if case % 2:
            broken = np.frombuffer(data, np.uint8).copy()
            broken[rng.integers(0, len(data), 8)] = rng.integers(0, 256, 8)
            broken = broken.tobytes()
        else:
            edited = json.loads(json.dumps(header))
            obj, key = edited, None
            for _ in range(int(rng.integers(1, 6))):
                if not isinstance(obj, (dict, list)) or not obj:
                    break
                keys = list(obj) if isinstance(obj, dict) else list(range(len(obj)))
                parent, key = obj, keys[int(rng.integers(len(keys)))]
                obj = parent[key]
            if key is not None:
                parent[key] = junk[int(rng.integers(len(junk)))]
            broken = pack_glb(edited, binary)
        try:
            read_skinned(broken)
        except AssetError:
            pass


# ---------------------------------------------------------------------------------------------- all 102 models


def test_all_quaternius_models(shared_dir):
    """Every model reads; the bind pose (identity Motion) gives back the rest mesh; and on frames of up to three
    clips, LBS with the file's skinning matrices equals LBS with our Motion + FK (to 1e-4 of the bbox diagonal)
    wherever the clip is representable as a Motion; where it is not, motion_drift says so."""
    files = sorted(glob.glob(str(shared_dir / "data" / "rigged" / "quaternius" / "*" / "*.glb")))
    assert len(files) == 102
    exact, lossy = [], []
    for path in files:
        asset = read_skinned(path)
        rig, kept = prune_helper_joints(asset.rig)
        vertices = asset.mesh.vertices
        diag = np.linalg.norm(np.ptp(vertices, axis=0))
        identity = np.broadcast_to(np.eye(4), (1, rig.num_joints, 4, 4))
        np.testing.assert_allclose(motion_lbs(rig, identity, vertices)[0], vertices, atol=1e-6 * diag)
        worst = drift = 0.0
        for clip in asset.clips[:3]:
            frames = clip.skinning[[clip.num_frames // 3, 2 * clip.num_frames // 3]][:, kept]
            err = np.abs(motion_lbs(rig, frames, vertices) - file_lbs(asset, frames, rig.weights)).max() / diag
            worst, drift = max(worst, err), max(drift, motion_drift(frames, rig).max() / diag)
        if asset.clips:
            (exact if drift < 1e-6 else lossy).append(path)
            assert worst < 1e-4 or drift > 1e-5, f"{path}: LBS error {worst:.2e} that motion_drift does not explain"
            if drift < 1e-6:
                assert worst < 1e-4, path
    assert len(exact) >= 30 and len(exact) + len(lossy) == 80


def test_each_primitive_keeps_its_material():
    """Four primitives (two base colours, a texture, vertex colours without a material) stay four materials in
    part order, with the vertices of the parts stacked unchanged and UVs zero-filled where a part has none."""
    from trimesh.visual.material import MultiMaterial

    from services.assets.gltf_reader import read_mesh
    from tests.helpers_gltf import MULTI_MATERIAL_COLOUR, MULTI_MATERIAL_TEXEL, multi_material_glb

    mesh = read_mesh(multi_material_glb())
    assert len(mesh.vertices) == 16 and len(mesh.faces) == 8
    np.testing.assert_allclose(mesh.vertices[4:8, 0], [1.5, 2.5, 2.5, 1.5])
    material = mesh.visual.material
    assert isinstance(material, MultiMaterial) and len(material.materials) == 4
    assert mesh.visual.face_materials.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    red, blue, textured, coloured = material.materials
    assert [red.name, blue.name, textured.name] == ["red", "blue", "textured"]
    assert red.baseColorFactor.tolist() == [204, 13, 13, 255] and blue.baseColorFactor.tolist() == [13, 13, 204, 255]
    assert textured.baseColorTexture.convert("RGBA").getpixel((0, 0)) == MULTI_MATERIAL_TEXEL
    assert coloured.baseColorFactor.tolist() == list(MULTI_MATERIAL_COLOUR) and coloured.baseColorTexture is None
    uv = mesh.visual.uv
    assert uv.shape == (16, 2) and not uv[:8].any() and not uv[12:].any()
    np.testing.assert_allclose(uv[8:12], [[0, 0], [1, 0], [1, 1], [0, 1]])  # glTF v flipped to trimesh's


def test_clownfish_materials_and_single_material_file(fixtures_dir):
    from trimesh.visual.material import MultiMaterial

    from services.assets.gltf_reader import read_mesh

    header = json.loads(pygltflib.GLTF2().load_binary(str(fixtures_dir / "quaternius" / "Clownfish.glb"))
                        .to_json())
    asset = read_skinned(fixtures_dir / "quaternius" / "Clownfish.glb", load_clips=False)
    material = asset.mesh.visual.material
    assert isinstance(material, MultiMaterial) and len(material.materials) == len(header["materials"]) == 4
    got = sorted(m.baseColorFactor.tolist() for m in material.materials)
    want = sorted(np.round(np.array(m["pbrMetallicRoughness"]["baseColorFactor"]) * 255).tolist()
                  for m in header["materials"])
    assert got == want
    assert len(asset.mesh.vertices) == len(asset.rig.weights)
    frog = read_mesh(fixtures_dir / "quaternius" / "Mech_FinnTheFrog-transformed.glb")
    assert not isinstance(frog.visual.material, MultiMaterial) and frog.visual.material.baseColorTexture is not None
