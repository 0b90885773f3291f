"""Test helpers: read a skinned GLB back with pygltflib, independently of the writer, and pose it from its own data
(joint node TRS + inverse bind matrices); load the fixtures."""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pygltflib as gl
import trimesh

from services.assets.mesh_io import load_mesh
from services.assets.rignet import read_rignet
from services.rig.rig import Rig

FIXTURES = Path(__file__).resolve().parent / "fixtures"
FISH = FIXTURES / "fish"
CLOWNFISH = FIXTURES / "quaternius" / "Clownfish.glb"

_DTYPES = {gl.UNSIGNED_BYTE: np.uint8, gl.UNSIGNED_SHORT: np.uint16, gl.UNSIGNED_INT: np.uint32, gl.FLOAT: np.float32}
_WIDTH = {gl.SCALAR: 1, gl.VEC2: 2, gl.VEC3: 3, gl.VEC4: 4, gl.MAT4: 16}


def load_gltf(path_or_bytes: str | Path | bytes) -> gl.GLTF2:
    if isinstance(path_or_bytes, (bytes, bytearray)):
        return gl.GLTF2.load_from_bytes(bytes(path_or_bytes))
    return gl.GLTF2().load_binary(str(path_or_bytes))


def view_bytes(gltf: gl.GLTF2, view_index: int) -> bytes:
    view = gltf.bufferViews[view_index]
    return gltf.binary_blob()[view.byteOffset : view.byteOffset + view.byteLength]


def accessor_data(gltf: gl.GLTF2, index: int) -> np.ndarray:
    """The stored values of an accessor, (count, width) in its component type (normalised ints not scaled)."""
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = np.dtype(_DTYPES[acc.componentType])
    width = _WIDTH[acc.type]
    stride = view.byteStride or dtype.itemsize * width
    start = view.byteOffset + (acc.byteOffset or 0)
    raw = np.frombuffer(gltf.binary_blob(), dtype=np.uint8, count=stride * (acc.count - 1) + dtype.itemsize * width,
                        offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(acc.count, dtype.itemsize * width), strides=(stride, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(acc.count, width)


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw -> (..., 3, 3), in float64 numpy (independent of services.rig.kinematics)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(q.shape[:-1] + (3, 3))


@dataclass
class ReadBack:
    """What a skinned GLB says, in the skin's joint order: positions (V, 3), faces (F, 3) of all primitives,
    weights (V, J) dequantised, names, parents (J,) (-1 for the root), rest TRS of each joint node (translation
    (J, 3), rotation (J, 4) xyzw, scale (J, 3)), ibm (J, 4, 4) row-major, joint_nodes (node index per joint)."""

    gltf: gl.GLTF2
    positions: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    names: list[str]
    parents: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray
    scale: np.ndarray
    ibm: np.ndarray
    joint_nodes: list[int]

    @classmethod
    def load(cls, path_or_bytes: str | Path | bytes) -> "ReadBack":
        g = load_gltf(path_or_bytes)
        mesh_node = next(n for n in g.nodes if n.skin is not None)
        skin, prims = g.skins[mesh_node.skin], g.meshes[mesh_node.mesh].primitives
        attrs = prims[0].attributes
        positions = accessor_data(g, attrs.POSITION).astype(np.float64)
        faces = np.concatenate([accessor_data(g, p.indices).reshape(-1, 3) for p in prims]).astype(np.int64)
        J = len(skin.joints)
        weights = np.zeros((len(positions), J))
        s = 0
        while getattr(attrs, f"JOINTS_{s}", None) is not None:
            jt = accessor_data(g, getattr(attrs, f"JOINTS_{s}")).astype(np.int64)
            acc = g.accessors[getattr(attrs, f"WEIGHTS_{s}")]
            wt = accessor_data(g, getattr(attrs, f"WEIGHTS_{s}")).astype(np.float64)
            if acc.normalized:
                wt /= np.iinfo(_DTYPES[acc.componentType]).max
            np.add.at(weights, (np.arange(len(positions))[:, None].repeat(4, 1), jt), wt)
            s += 1
        parent_node = {c: i for i, n in enumerate(g.nodes) for c in n.children}
        slot = {node: j for j, node in enumerate(skin.joints)}
        parents = np.array([slot.get(parent_node.get(node), -1) for node in skin.joints])
        nodes = [g.nodes[i] for i in skin.joints]
        return cls(
            gltf=g,
            positions=positions,
            faces=faces,
            weights=weights,
            names=[n.name for n in nodes],
            parents=parents,
            translation=np.array([n.translation or [0.0, 0.0, 0.0] for n in nodes], dtype=np.float64),
            rotation=np.array([n.rotation or [0.0, 0.0, 0.0, 1.0] for n in nodes], dtype=np.float64),
            scale=np.array([n.scale or [1.0, 1.0, 1.0] for n in nodes], dtype=np.float64),
            ibm=accessor_data(g, skin.inverseBindMatrices).reshape(J, 4, 4).transpose(0, 2, 1).astype(np.float64),
            joint_nodes=list(skin.joints),
        )

    def keyframes(self, animation: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> (times (T,), rotation (T, J, 4), translation (T, J, 3)): every joint's local TRS at each key of the
        animation's (shared) input; joints without a channel keep their rest values."""
        anim = self.gltf.animations[animation]
        inputs = {anim.samplers[c.sampler].input for c in anim.channels}
        assert len(inputs) == 1, "expected one shared input accessor"
        times = accessor_data(self.gltf, inputs.pop())[:, 0].astype(np.float64)
        T = len(times)
        rot = np.repeat(self.rotation[None], T, 0)
        trans = np.repeat(self.translation[None], T, 0)
        slot = {node: j for j, node in enumerate(self.joint_nodes)}
        for c in anim.channels:
            assert anim.samplers[c.sampler].interpolation == "LINEAR"
            values = accessor_data(self.gltf, anim.samplers[c.sampler].output).astype(np.float64)
            j = slot[c.target.node]
            if c.target.path == "rotation":
                rot[:, j] = values
            elif c.target.path == "translation":
                trans[:, j] = values
            else:
                raise AssertionError(f"unexpected channel path {c.target.path}")
        return times, rot, trans

    def skin_vertices(self, rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
        """Posed vertices (V, 3) for joint local rotations (J, 4) xyzw and translations (J, 3) (default: rest),
        by the glTF rule v' = sum_j w_j * world_j @ ibm_j @ v."""
        rotation = self.rotation if rotation is None else rotation
        translation = self.translation if translation is None else translation
        J = len(self.names)
        local = np.tile(np.eye(4), (J, 1, 1))
        local[:, :3, :3] = quat_matrix(rotation) * self.scale[:, None, :]
        local[:, :3, 3] = translation
        world = np.empty_like(local)
        for j in range(J):  # parents come first in the skin order written here; check that too
            assert self.parents[j] < j
            world[j] = local[j] if self.parents[j] < 0 else world[self.parents[j]] @ local[j]
        skin = world @ self.ibm
        v = np.concatenate([self.positions, np.ones((len(self.positions), 1))], axis=1)
        per_joint = np.einsum("jab,vb->vja", skin, v)[..., :3]
        return np.einsum("vj,vja->va", self.weights, per_joint)


def fish() -> tuple[trimesh.Trimesh, Rig]:
    """The textured fish fixture: (mesh with V = 1146 vertices in OBJ order, Rig with 29 joints)."""
    mesh = load_mesh(FISH / "mesh.obj", keep_vertex_order=True)
    return mesh, read_rignet(FISH / "rig.txt", mesh.vertices)


def pack_glb(header: dict, binary: bytes = b"") -> bytes:
    """A GLB container around a glTF JSON ``header`` and a BIN chunk (padded to 4 bytes as the spec asks)."""
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    if binary:
        chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
    return b"glTF" + struct.pack("<II", 2, 12 + len(chunks)) + chunks
