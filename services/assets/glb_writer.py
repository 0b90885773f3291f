"""Write a rigged, optionally animated mesh as binary glTF 2.0 (GLB) with pygltflib.

Layout of every file written here (the export rules of shared/reference/service_conventions.md §4):
- node 0 is the skinned mesh, a scene root with no transform; nodes 1..J are the Rig's joints in Rig order, each
  with its rest local translation and no rotation or scale; node 1 (the Rig root) is the other scene root and the
  skin's ``skeleton``;
- one mesh with one primitive per material; the primitives share the vertex attributes POSITION (with min/max),
  NORMAL, TEXCOORD_0 and COLOR_0 where the input has them (TEXCOORD_0 only on textured primitives when some are),
  and JOINTS_n/WEIGHTS_n (four influences per set);
- inverse bind matrices are T(-joint position), since rest rotations are identity;
- with a Motion, one animation: a LINEAR rotation channel for every joint and a translation channel for the root
  (rest position + root displacement), keyed at ``t / fps``;
- base-colour textures are embedded (JPEG stays JPEG, anything else becomes PNG); other texture slots are not written;
- every bufferView starts on a 4-byte boundary.
"""
from __future__ import annotations

import hashlib
import io
import os
import tempfile
from pathlib import Path
from typing import BinaryIO

import numpy as np
import pygltflib as gl
import trimesh
from trimesh.visual.material import MultiMaterial, PBRMaterial, SimpleMaterial

from services.rig.motion import Motion
from services.rig.rig import Rig

WEIGHT_SCALES = {"uint8": 255, "uint16": 65535, "float": None}
MAX_INFLUENCES = 8

_COMPONENT = {
    np.dtype(np.uint8): gl.UNSIGNED_BYTE,
    np.dtype(np.uint16): gl.UNSIGNED_SHORT,
    np.dtype(np.uint32): gl.UNSIGNED_INT,
    np.dtype(np.float32): gl.FLOAT,
}
_TYPE = {1: gl.SCALAR, 2: gl.VEC2, 3: gl.VEC3, 4: gl.VEC4, 16: gl.MAT4}


def pack_influences(
    weights: np.ndarray, influences: int = 4, weight_format: str = "uint16"
) -> tuple[np.ndarray, np.ndarray]:
    """Dense skin weights (V, J) -> glTF joint and weight sets.

    Keeps each vertex's ``influences`` (1..8) largest weights, renormalises them, then quantises so that every row
    sums to 1 exactly in the stored format: 255 or 65535 for normalised ``uint8``/``uint16`` (largest-remainder
    rounding), float32 rounding for ``float``. Slots follow the decreasing unquantised weight; a slot whose stored
    weight is 0 has joint 0, so no joint index repeats among a row's nonzero weights.
    Returns (joints (V, 4*S) uint16, weights (V, 4*S) uint8 | uint16 | float32) with S = ceil(influences / 4).
    """
    if not 1 <= influences <= MAX_INFLUENCES:
        raise ValueError(f"influences must be in 1..{MAX_INFLUENCES}, got {influences}")
    if weight_format not in WEIGHT_SCALES:
        raise ValueError(f"weight_format must be one of {sorted(WEIGHT_SCALES)}, got {weight_format!r}")
    W = np.asarray(weights, dtype=np.float64)
    V, J = W.shape
    if J > 65536:
        raise ValueError(f"{J} joints do not fit unsigned short joint indices")
    k = min(influences, J)
    idx = np.argpartition(-W, k - 1, axis=1)[:, :k] if k < J else np.broadcast_to(np.arange(J), (V, J))
    w = np.take_along_axis(W, idx, axis=1)
    order = np.argsort(-w, axis=1, kind="stable")
    idx, w = np.take_along_axis(idx, order, axis=1), np.take_along_axis(w, order, axis=1)
    w /= w.sum(axis=1, keepdims=True)
    scale = WEIGHT_SCALES[weight_format]
    if scale is None:
        q = w.astype(np.float32)
        residual = 1.0 - q.astype(np.float64).sum(axis=1)
        q[:, 0] = (q[:, 0].astype(np.float64) + residual).astype(np.float32)
    else:
        x = w * scale
        q = np.floor(x)
        short = np.clip(np.rint(scale - q.sum(axis=1)), 0, k).astype(np.int64)
        order = np.argsort(-(x - q), axis=1, kind="stable")
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.broadcast_to(np.arange(k), (V, k)), axis=1)
        q = (q + (rank < short[:, None])).astype(np.uint8 if scale == 255 else np.uint16)
    slots = 4 * -(-influences // 4)
    joints_out = np.zeros((V, slots), dtype=np.uint16)
    weights_out = np.zeros((V, slots), dtype=q.dtype)
    joints_out[:, :k] = np.where(q > 0, idx, 0)
    weights_out[:, :k] = q
    return joints_out, weights_out


def unpack_influences(joints: np.ndarray, weights: np.ndarray, num_joints: int) -> np.ndarray:
    """Inverse of :func:`pack_influences`: joints (V, 4*S), weights (V, 4*S) stored values -> dense (V, J) float64."""
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(weights.dtype, 1.0)
    dense = np.zeros((joints.shape[0], num_joints), dtype=np.float64)
    rows = np.broadcast_to(np.arange(joints.shape[0])[:, None], joints.shape)
    np.add.at(dense, (rows, joints.astype(np.int64)), weights.astype(np.float64) / scale)
    return dense


class _Builder:
    """Accumulates the BIN chunk and the glTF objects that point into it."""

    def __init__(self) -> None:
        self.gltf = gl.GLTF2(asset=gl.Asset(version="2.0", generator="Puppeteer3D glb_writer"))
        self.blob = bytearray()
        self._textures: dict[int, int] = {}
        self._materials: dict[int, int] = {}

    def view(self, data: bytes, target: int | None = None) -> int:
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.gltf.bufferViews.append(
            gl.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data), target=target)
        )
        self.blob += data
        return len(self.gltf.bufferViews) - 1

    def accessor(
        self, array: np.ndarray, target: int | None = None, normalized: bool = False, bounds: bool = False,
        type_: str | None = None,
    ) -> int:
        """array (N,) or (N, C) of uint8/uint16/uint32/float32; ``type_`` overrides the type guessed from C."""
        a = np.ascontiguousarray(array)
        width = 1 if a.ndim == 1 else int(np.prod(a.shape[1:]))
        acc = gl.Accessor(
            bufferView=self.view(a.tobytes(), target),
            componentType=_COMPONENT[a.dtype],
            normalized=normalized,
            count=int(a.shape[0]),
            type=type_ or _TYPE[width],
        )
        if bounds:
            flat = a.reshape(a.shape[0], -1)
            acc.min = flat.min(axis=0).tolist()
            acc.max = flat.max(axis=0).tolist()
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def texture(self, image) -> int:
        """A PIL image -> texture index (each image is embedded once)."""
        if id(image) not in self._textures:
            data, mime = _encode_image(image)
            self.gltf.images.append(gl.Image(bufferView=self.view(data), mimeType=mime))
            if not self.gltf.samplers:
                self.gltf.samplers.append(
                    gl.Sampler(magFilter=gl.LINEAR, minFilter=gl.LINEAR_MIPMAP_LINEAR, wrapS=gl.REPEAT, wrapT=gl.REPEAT)
                )
            self.gltf.textures.append(gl.Texture(sampler=0, source=len(self.gltf.images) - 1))
            self._textures[id(image)] = len(self.gltf.textures) - 1
        return self._textures[id(image)]

    def material(self, material, textured: bool) -> int:
        """A trimesh material (or None for a plain white one) -> material index (each is written once)."""
        if id(material) not in self._materials:
            self.gltf.materials.append(self._convert_material(material, textured))
            self._materials[id(material)] = len(self.gltf.materials) - 1
        return self._materials[id(material)]

    def _convert_material(self, material, textured: bool) -> gl.Material:
        if material is None:
            return gl.Material(
                name="default",
                pbrMetallicRoughness=gl.PbrMetallicRoughness(metallicFactor=0.0, roughnessFactor=1.0),
            )
        if isinstance(material, SimpleMaterial):
            pbr, metallic = material.to_pbr(), 0.0  # OBJ-style materials are not metals
        elif isinstance(material, PBRMaterial):
            pbr, metallic = material, material.metallicFactor
        else:
            raise TypeError(f"unsupported material type {type(material).__name__}")
        base = pbr.baseColorFactor
        out = gl.Material(
            name=material.name,
            pbrMetallicRoughness=gl.PbrMetallicRoughness(
                baseColorFactor=[1.0] * 4 if base is None else (np.asarray(base, np.float64) / 255.0).tolist(),
                metallicFactor=None if metallic is None else float(metallic),
                roughnessFactor=None if pbr.roughnessFactor is None else float(pbr.roughnessFactor),
            ),
            emissiveFactor=None if pbr.emissiveFactor is None else np.asarray(pbr.emissiveFactor, float).tolist(),
            alphaMode=pbr.alphaMode or gl.OPAQUE,
            alphaCutoff=None if pbr.alphaMode != gl.MASK else pbr.alphaCutoff,
            doubleSided=bool(pbr.doubleSided),
        )
        if textured and pbr.baseColorTexture is not None:
            out.pbrMetallicRoughness.baseColorTexture = gl.TextureInfo(index=self.texture(pbr.baseColorTexture))
        return out

    def to_bytes(self) -> bytes:
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.gltf.buffers = [gl.Buffer(byteLength=len(self.blob))]
        self.gltf.set_binary_blob(bytes(self.blob))
        return b"".join(self.gltf.save_to_bytes())


def _encode_image(image) -> tuple[bytes, str]:
    """PIL image -> (encoded bytes, MIME type): JPEG sources stay JPEG (quality 95), everything else is PNG."""
    buf = io.BytesIO()
    if image.format == "JPEG":
        image.convert("RGB").save(buf, format="JPEG", quality=95)
        return buf.getvalue(), "image/jpeg"
    if image.mode not in ("L", "LA", "RGB", "RGBA"):
        image = image.convert("RGBA" if "A" in image.getbands() else "RGB")
    image.save(buf, format="PNG")
    return buf.getvalue(), "image/png"


def _surface(mesh: trimesh.Trimesh) -> tuple[np.ndarray | None, np.ndarray | None, list[tuple[object, np.ndarray]]]:
    """mesh -> (uv (V, 2) or None, vertex colours (V, 4) uint8 or None, [(material or None, faces (F_i, 3))])."""
    V, visual, faces = len(mesh.vertices), mesh.visual, np.asarray(mesh.faces)
    if visual.kind in ("vertex", "face"):
        return None, np.asarray(visual.vertex_colors, dtype=np.uint8), [(None, faces)]
    if not isinstance(visual, trimesh.visual.TextureVisuals):
        return None, None, [(None, faces)]
    uv = None if visual.uv is None else np.asarray(visual.uv, dtype=np.float64)
    if uv is not None and uv.shape != (V, 2):
        raise ValueError(f"uv has shape {uv.shape} for {V} vertices")
    color = visual.vertex_attributes.get("color")
    colors = None if color is None else np.asarray(color, dtype=np.uint8)
    material = visual.material
    if isinstance(material, MultiMaterial):
        if visual.face_materials is None:
            raise ValueError("a MultiMaterial needs face_materials")
        fm = np.asarray(visual.face_materials, dtype=np.int64)
        parts = [(material.materials[i], faces[fm == i]) for i in np.unique(fm)]
    else:
        parts = [(material, faces)]
    return uv, colors, parts


def _base_texture(material):
    """The base-colour image of a trimesh material (None for none, or for no material)."""
    if isinstance(material, SimpleMaterial):
        return material.image
    return getattr(material, "baseColorTexture", None)


def _unit_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    """(V, 3) float32 unit vertex normals; vertices without one (unreferenced, degenerate) get +Y."""
    n = np.asarray(mesh.vertex_normals, dtype=np.float64)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    ok = np.isfinite(length[:, 0]) & (length[:, 0] > 1e-12)
    n = np.where(ok[:, None], n / np.where(ok[:, None], length, 1.0), [0.0, 1.0, 0.0])
    return n.astype(np.float32)


def _inverse_bind_matrices(joints: np.ndarray) -> np.ndarray:
    """joints (J, 3) rest positions -> (J, 16) float32 column-major T(-joint)."""
    ibm = np.tile(np.eye(4, dtype=np.float32).reshape(16), (len(joints), 1))
    ibm[:, 12:15] = -joints
    return ibm


def _continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """(T, J, 4) -> the same rotations, unit length in float32, with signs chosen so neighbouring keys have
    dot >= 0 (slerp between them then takes the short way in every player)."""
    q = np.asarray(q, dtype=np.float64)
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    signs = np.concatenate([np.ones((1, q.shape[1])), np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)])
    q = q * signs[..., None]
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)


def _add_animation(b: _Builder, rig: Rig, motion: Motion) -> None:
    J, T = rig.num_joints, motion.num_frames
    if motion.rotations.shape[1] != J:
        raise ValueError(f"motion has {motion.rotations.shape[1]} joints, rig has {J}")
    if T < 1:
        raise ValueError("motion has no frames")
    times = motion.times.astype(np.float32)
    if T > 1 and not np.all(np.diff(times) > 0):
        raise ValueError("frame times are not strictly increasing in float32")
    t_acc = b.accessor(times, bounds=True)
    q = _continuous_quaternions(motion.rotations)
    samplers, channels = [], []
    for j in range(J):
        samplers.append(gl.AnimationSampler(input=t_acc, output=b.accessor(q[:, j]), interpolation=gl.ANIM_LINEAR))
        channels.append(gl.AnimationChannel(sampler=j, target=gl.AnimationChannelTarget(node=1 + j, path=gl.ROTATION)))
    root_pos = (rig.joints[0][None].astype(np.float64) + motion.root_translation).astype(np.float32)
    samplers.append(gl.AnimationSampler(input=t_acc, output=b.accessor(root_pos), interpolation=gl.ANIM_LINEAR))
    channels.append(gl.AnimationChannel(sampler=J, target=gl.AnimationChannelTarget(node=1, path=gl.TRANSLATION)))
    b.gltf.animations.append(gl.Animation(name=motion.name, samplers=samplers, channels=channels))


def encode_glb(
    mesh: trimesh.Trimesh, rig: Rig, motion: Motion | None = None, influences: int = 4, weight_format: str = "uint16",
    extras: dict | None = None,
) -> tuple[bytes, dict]:
    """Build the GLB in memory. ``mesh`` has V vertices and ``rig.weights`` is (V, J). ``extras`` (JSON values)
    becomes ``asset.extras``.

    Returns (GLB bytes, summary) with summary keys ``bytes``, ``sha256``, ``vertices``, ``faces``, ``joints``,
    ``primitives``, ``materials``, ``textures``, ``influences``, ``weight_format``, ``max_weight_error`` (largest
    |written - rig| weight over all vertices and joints, from top-k and quantisation), ``frames``, ``fps``,
    ``duration_s``.
    """
    V = len(mesh.vertices)
    rig.validate(num_vertices=V)
    if rig.weights is None:
        raise ValueError("the rig has no skin weights")
    J = rig.num_joints
    b = _Builder()
    if extras:
        b.gltf.asset.extras = extras
    uv, colors, parts = _surface(mesh)

    positions = np.asarray(mesh.vertices, dtype=np.float32)
    attrs = {
        "POSITION": b.accessor(positions, gl.ARRAY_BUFFER, bounds=True),
        "NORMAL": b.accessor(_unit_normals(mesh), gl.ARRAY_BUFFER),
    }
    if uv is not None:
        flipped = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)  # trimesh's v runs up, glTF's runs down
        attrs["TEXCOORD_0"] = b.accessor(flipped.astype(np.float32), gl.ARRAY_BUFFER)
    if colors is not None:
        rgba = colors if colors.shape[1] == 4 else np.concatenate([colors, np.full((V, 1), 255, np.uint8)], 1)
        attrs["COLOR_0"] = b.accessor(rgba, gl.ARRAY_BUFFER, normalized=True)
    joint_sets, weight_sets = pack_influences(rig.weights, influences, weight_format)
    joint_dtype = np.uint8 if J <= 256 else np.uint16
    for s in range(joint_sets.shape[1] // 4):
        cols = slice(4 * s, 4 * s + 4)
        attrs[f"JOINTS_{s}"] = b.accessor(joint_sets[:, cols].astype(joint_dtype), gl.ARRAY_BUFFER)
        attrs[f"WEIGHTS_{s}"] = b.accessor(
            weight_sets[:, cols], gl.ARRAY_BUFFER, normalized=weight_format != "float"
        )

    index_dtype = np.uint16 if V <= 65535 else np.uint32
    primitives = []
    # when some primitives sample a texture, only they get the (shared) UVs: the validator reports TEXCOORD_0 on an
    # untextured primitive of a multi-material mesh as an unused object
    sampled = {id(m) for m, _ in parts if _base_texture(m) is not None}
    for material, faces in parts:
        own = {k: v for k, v in attrs.items() if k != "TEXCOORD_0" or not sampled or id(material) in sampled}
        primitives.append(
            gl.Primitive(
                attributes=gl.Attributes(**own),
                indices=b.accessor(faces.reshape(-1).astype(index_dtype), gl.ELEMENT_ARRAY_BUFFER),
                material=b.material(material, textured=uv is not None),
                mode=gl.TRIANGLES,
            )
        )
    name = str(mesh.metadata.get("name") or "mesh")
    b.gltf.meshes.append(gl.Mesh(name=name, primitives=primitives))

    kids = rig.children()
    offsets = rig.local_offsets()
    b.gltf.nodes.append(gl.Node(name=name, mesh=0, skin=0))
    for j in range(J):
        b.gltf.nodes.append(
            gl.Node(name=rig.names[j], translation=offsets[j].tolist(), children=[1 + c for c in kids[j]])
        )
    ibm = b.accessor(_inverse_bind_matrices(rig.joints), type_=gl.MAT4)
    b.gltf.skins.append(gl.Skin(name="skin", inverseBindMatrices=ibm, skeleton=1, joints=list(range(1, J + 1))))
    b.gltf.scenes.append(gl.Scene(name="scene", nodes=[0, 1]))
    b.gltf.scene = 0
    if motion is not None:
        _add_animation(b, rig, motion)

    data = b.to_bytes()
    written = unpack_influences(joint_sets, weight_sets, J)
    frames = 0 if motion is None else motion.num_frames
    return data, {
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "vertices": V,
        "faces": int(len(mesh.faces)),
        "joints": J,
        "primitives": len(primitives),
        "materials": len(b.gltf.materials),
        "textures": len(b.gltf.textures),
        "influences": influences,
        "weight_format": weight_format,
        "max_weight_error": float(np.abs(written - rig.weights).max()),
        "frames": frames,
        "fps": None if motion is None else float(motion.fps),
        "duration_s": 0.0 if motion is None else float((frames - 1) / motion.fps),
    }


def write_glb(
    mesh: trimesh.Trimesh,
    rig: Rig,
    path_or_file: str | os.PathLike | BinaryIO,
    motion: Motion | None = None,
    influences: int = 4,
    weight_format: str = "uint16",
    extras: dict | None = None,
) -> dict:
    """Write the GLB to a path (atomically: a temporary file in the same folder, then rename) or to a binary file
    object. Returns :func:`encode_glb`'s summary, plus ``path`` when a path was given."""
    data, summary = encode_glb(mesh, rig, motion, influences, weight_format, extras)
    if hasattr(path_or_file, "write"):
        path_or_file.write(data)
        return summary
    path = Path(path_or_file)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return {**summary, "path": str(path)}
