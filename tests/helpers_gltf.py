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


MULTI_MATERIAL_RGBA = [(0.8, 0.05, 0.05, 1.0), (0.05, 0.05, 0.8, 1.0)]  # factors of the first two primitives
MULTI_MATERIAL_TEXEL = (20, 200, 40, 255)  # the third primitive's 4x4 texture
MULTI_MATERIAL_COLOUR = (230, 210, 20, 255)  # the fourth primitive's COLOR_0 (it has no material)


def multi_material_glb() -> bytes:
    """A GLB with one mesh of four unit quads side by side along x (4 vertices, 2 faces each), one primitive each:
    0 and 1 with the base colour factors :data:`MULTI_MATERIAL_RGBA`, 2 with a 4x4 PNG base-colour texture
    (:data:`MULTI_MATERIAL_TEXEL`, TEXCOORD_0), 3 with vertex colours :data:`MULTI_MATERIAL_COLOUR` and no material."""
    import io

    from PIL import Image

    blob, views, accessors, primitives = bytearray(), [], [], []

    def add(data: bytes, accessor: dict | None = None) -> int:
        blob.extend(b"\0" * (-len(blob) % 4))
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        blob.extend(data)
        if accessor is None:
            return len(views) - 1
        accessors.append({"bufferView": len(views) - 1, **accessor})
        return len(accessors) - 1

    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    faces = np.array([0, 1, 2, 0, 2, 3], np.uint16)
    for k in range(4):
        pos = quad + np.array([1.5 * k, 0, 0], np.float32)
        attrs = {"POSITION": add(pos.tobytes(), {"componentType": 5126, "count": 4, "type": "VEC3",
                                                 "min": pos.min(0).tolist(), "max": pos.max(0).tolist()})}
        if k == 2:
            uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
            attrs["TEXCOORD_0"] = add(uv.tobytes(), {"componentType": 5126, "count": 4, "type": "VEC2"})
        if k == 3:
            rgba = np.tile(np.array(MULTI_MATERIAL_COLOUR, np.uint8), (4, 1))
            attrs["COLOR_0"] = add(rgba.tobytes(), {"componentType": 5121, "normalized": True, "count": 4,
                                                    "type": "VEC4"})
        prim = {"attributes": attrs, "indices": add(faces.tobytes(), {"componentType": 5123, "count": 6,
                                                                      "type": "SCALAR"})}
        if k < 3:
            prim["material"] = k
        primitives.append(prim)
    png = io.BytesIO()
    Image.fromarray(np.tile(np.array(MULTI_MATERIAL_TEXEL, np.uint8), (4, 4, 1))).save(png, format="PNG")
    image_view = add(png.getvalue())
    header = {
        "asset": {"version": "2.0"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": "quads"}],
        "meshes": [{"name": "quads", "primitives": primitives}],
        "materials": [
            {"name": "red", "pbrMetallicRoughness": {"baseColorFactor": list(MULTI_MATERIAL_RGBA[0]),
                                                     "metallicFactor": 0.0}},
            {"name": "blue", "pbrMetallicRoughness": {"baseColorFactor": list(MULTI_MATERIAL_RGBA[1]),
                                                      "metallicFactor": 0.0}},
            {"name": "textured", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0}},
        ],
        "textures": [{"source": 0, "sampler": 0}], "samplers": [{}],
        "images": [{"bufferView": image_view, "mimeType": "image/png"}],
        "accessors": accessors, "bufferViews": views, "buffers": [{"byteLength": len(blob) + (-len(blob) % 4)}],
    }
    return pack_glb(header, bytes(blob))


def primitive_looks(gltf: gl.GLTF2, decimals: int = 2, sort: bool = True) -> list[tuple]:
    """Per primitive of every mesh (sorted, or in file order with ``sort=False``): (base colour RGBA =
    baseColorFactor times the first COLOR_0 value, rounded to ``decimals``; RGBA of the base-colour texture's first
    texel or None; number of triangles) — what the primitive looks like."""
    import io

    from PIL import Image

    looks = []
    for mesh in gltf.meshes:
        for p in mesh.primitives:
            pbr = gltf.materials[p.material].pbrMetallicRoughness if p.material is not None else None
            rgba = np.array(pbr.baseColorFactor if pbr and pbr.baseColorFactor else [1.0] * 4, np.float64)
            if p.attributes.COLOR_0 is not None:
                acc = gltf.accessors[p.attributes.COLOR_0]
                colour = accessor_data(gltf, p.attributes.COLOR_0)[0].astype(np.float64)
                colour = colour / np.iinfo(_DTYPES[acc.componentType]).max if acc.normalized else colour
                rgba[:len(colour)] *= colour
            texel = None
            if pbr and pbr.baseColorTexture is not None:
                image = gltf.images[gltf.textures[pbr.baseColorTexture.index].source]
                texel = tuple(Image.open(io.BytesIO(view_bytes(gltf, image.bufferView))).convert("RGBA")
                              .getpixel((0, 0)))
            triangles = gltf.accessors[p.indices].count // 3
            looks.append((tuple(float(c) for c in np.round(rgba, decimals)), texel, triangles))
    return sorted(looks, key=repr) if sort else looks
