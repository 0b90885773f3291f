"""Read a skinned, animated glTF 2.0 file (GLB or .gltf) into a bind-pose mesh, a :class:`Rig` and sampled clips.

Frames and matrices (4x4 column-vector convention, float64):

- ``M`` is the world matrix of a skinned mesh node in the file's default node pose, ``IBM_j`` the inverse bind
  matrix of joint j. The **bind matrix** of joint j is ``B_j = M @ inv(IBM_j)``: the joint's world frame when
  the mesh, shown at ``M @ v``, is in its bind pose. Rig joints are the translations of ``B_j``, the rest mesh
  is ``M @ v`` (so non-uniform or negative scale anywhere in the node tree ends up in the mesh frame).
- A clip frame's **skinning matrix** is ``S_j(t) = G_j(t) @ inv(B_j)`` with ``G_j(t)`` the joint's animated world
  matrix; the glTF-spec skinned vertex is then ``sum_j w_j S_j(t) @ x_rest``.

Policies (each leaves a line in ``SkinnedAsset.notes`` when it fires):

- **several skins / skinned nodes** are merged: joints are the union of their joint nodes. The *main* binding
  (the skinned node with the most vertices) gives each joint's bind matrix; a joint missing there takes it from
  the largest binding that has it. Vertices of a binding whose bind matrices differ are moved into the main bind
  pose with the file's own skinning (``x = sum_k w_k B_main,k inv(B_own,k) x``), exact when the difference is
  the same for all joints of a vertex.
- **unskinned mesh nodes** below a joint node are rigid parts (a gun in a hand): weight 1 on that joint, placed at
  the bind pose. Unskinned meshes outside the skeleton are static scenery and are left out (``skipped_meshes``).
- **weights**: NaN or negative weights count as 0, rows are renormalised; a vertex left with no weight is bound
  to the rig root.
- **the root**: a joint's rig parent is its nearest ancestor node among the joints. When that leaves several
  root joints, the rig root is their deepest common ancestor node (a real node of the file, e.g. the armature,
  added as a joint with zero weight) and the root joints become its children. Without a common ancestor, the
  root joint with the most joints below it becomes the root and the others its children. Joints are then
  ordered breadth-first from the root (skins may list children first). IK/pole helpers are kept here;
  :func:`services.rig.prune.prune_helper_joints` drops them.
- only triangle primitives (modes 4, 5, 6) are read; morph targets are ignored (base shape).
- **materials**: every primitive keeps its own material (:func:`services.assets.visuals.merge_meshes`): several
  give a ``MultiMaterial`` with ``face_materials``, a primitive without a material gets a plain one (of its mean
  vertex colour when it has COLOR_0); a file without any material keeps its vertex colours as ``ColorVisuals``.
  Primitives of one mesh that share their POSITION accessor (one per material, as glb_writer writes them) are one
  part, so their vertices are read once.
- Draco-compressed primitives (``KHR_draco_mesh_compression``) are decoded with DracoPy.

:func:`skinning_to_motion` turns a clip into a :class:`Motion`; it is exact when only rotations and the root's
translation move, and :func:`motion_drift` measures what it loses otherwise (IK targets or a "Body" bone
translated under a static "Root", scale keys).

The JSON chunk is parsed with :mod:`json` and checked here index by index (pygltflib's dataclass parsing costs
about 0.3 s per 650 KB file, more than all the rest of the reading), so every broken reference is an
:class:`AssetError` with code ``glb_index_out_of_range`` and every broken container ``glb_corrupt``.
"""
from __future__ import annotations

import base64
import binascii
import json
import os
import struct
from dataclasses import dataclass, field

import numpy as np
import trimesh
from trimesh.visual.material import MultiMaterial
from scipy.spatial.transform import Rotation

from services.assets.errors import AssetError
from services.assets.visuals import default_material, merge_meshes
from services.rig.motion import Motion
from services.rig.rig import Rig, RigError

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = b"glTF", 0x4E4F534A, 0x004E4942
_MAX_FRAMES = 18_000  # ten minutes at 30 fps: a longer clip is a broken key time, not an animation
# required extensions that change nothing we read, or that we decode
_KNOWN_EXTENSIONS = {"KHR_draco_mesh_compression", "KHR_mesh_quantization", "KHR_texture_transform",
                     "KHR_texture_basisu", "EXT_texture_webp", "KHR_lights_punctual", "KHR_materials_unlit",
                     "KHR_materials_emissive_strength", "KHR_materials_transmission", "KHR_materials_volume",
                     "KHR_materials_ior", "KHR_materials_specular", "KHR_materials_clearcoat",
                     "KHR_materials_sheen", "KHR_materials_variants"}


@dataclass
class Clip:
    """One animation sampled at ``fps``: ``skinning`` (T, J, 4, 4) float64 rest-to-posed matrices ``S_j(t)`` of
    the rig joints (frame t at time t / fps), and ``duration`` in seconds."""

    name: str
    fps: float
    skinning: np.ndarray
    duration: float

    @property
    def num_frames(self) -> int:
        return int(self.skinning.shape[0])


@dataclass
class SkinnedAsset:
    """``mesh`` (V vertices) in the bind pose, in the file's world frame; ``rig`` with weights (V, J) in the same
    frame; ``clips`` sampled per rig joint; ``joint_nodes`` (J,) the glTF node index of each rig joint;
    ``skipped_meshes`` names of static meshes left out; ``notes`` the policies that fired (see module doc);
    ``extras`` the file's ``asset.extras`` when it is a JSON object (a rigged GLB of ours: what made the rig)."""

    mesh: trimesh.Trimesh
    rig: Rig
    clips: list[Clip]
    joint_nodes: np.ndarray
    skipped_meshes: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    extras: dict = field(default_factory=dict)


def _bad(code: str, message: str) -> AssetError:
    return AssetError(code, message)


class _Document:
    """The parsed JSON of a glTF file plus its buffers, with checked access to objects and accessor data."""

    def __init__(self, header: dict, buffers: list[bytes]):
        self.header = header
        self.buffers = buffers

    def items(self, kind: str) -> list:
        value = self.header.get(kind, [])
        if not isinstance(value, list):
            raise _bad("glb_corrupt", f"glTF {kind!r} is not a list")
        return value

    def get(self, kind: str, index) -> dict:
        items = self.items(kind)
        if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < len(items):
            raise _bad("glb_index_out_of_range", f"{kind} index {index!r} is outside 0..{len(items) - 1}")
        item = items[index]
        if not isinstance(item, dict):
            raise _bad("glb_corrupt", f"{kind}[{index}] is not an object")
        return item

    def view(self, index) -> tuple[bytes, int, int, int | None]:
        """(buffer bytes, start, length, byteStride) of a bufferView, range-checked against its buffer."""
        view = self.get("bufferViews", index)
        buffer_index = view.get("buffer")
        if not isinstance(buffer_index, int) or not 0 <= buffer_index < len(self.buffers):
            raise _bad("glb_index_out_of_range", f"bufferView {index} names buffer {buffer_index!r}")
        data = self.buffers[buffer_index]
        start, length = _int(view.get("byteOffset", 0)), _int(view.get("byteLength"))
        if start < 0 or length < 0 or start + length > len(data):
            raise _bad("glb_index_out_of_range",
                       f"bufferView {index} spans bytes {start}..{start + length} of a {len(data)}-byte buffer")
        stride = view.get("byteStride")
        return data, start, length, None if stride is None else _int(stride)

    def view_bytes(self, index) -> bytes:
        data, start, length, _ = self.view(index)
        return data[start:start + length]

    def accessor(self, index) -> np.ndarray:
        """Accessor data as (count, width): float64 for float or normalized components, else int64."""
        acc = self.get("accessors", index)
        dtype, width = _accessor_format(acc, index)
        count = _int(acc.get("count"))
        if count < 0:
            raise _bad("glb_corrupt", f"accessor {index} has a negative count")
        if "bufferView" in acc:
            out = self._strided(acc["bufferView"], _int(acc.get("byteOffset", 0)), count, dtype, width,
                                f"accessor {index}")
        else:
            out = np.zeros((count, width), dtype=dtype)
        if "sparse" in acc:
            out = self._apply_sparse(acc["sparse"], out, dtype, width, index)
        return _to_numeric(out, acc)

    def _strided(self, view_index, offset: int, count: int, dtype, width: int, what: str) -> np.ndarray:
        data, start, length, stride = self.view(view_index)
        item = np.dtype(dtype).itemsize
        row = item * width
        stride = stride or row
        if offset < 0 or stride < row:
            raise _bad("glb_corrupt", f"{what} has byteOffset {offset} / byteStride {stride} smaller than allowed")
        end = offset + (stride * (count - 1) + row if count else 0)
        if end > length:
            raise _bad("glb_index_out_of_range", f"{what} needs {end} bytes of a {length}-byte bufferView")
        if count == 0:
            return np.zeros((0, width), dtype=dtype)
        return np.ndarray((count, width), dtype=np.dtype(dtype).newbyteorder("<"), buffer=data,
                          offset=start + offset, strides=(stride, item)).copy()

    def _apply_sparse(self, sparse: dict, out: np.ndarray, dtype, width: int, index: int) -> np.ndarray:
        if not isinstance(sparse, dict):
            raise _bad("glb_corrupt", f"accessor {index} sparse is not an object")
        n = _int(sparse.get("count"))
        idx, val = sparse.get("indices"), sparse.get("values")
        if not isinstance(idx, dict) or not isinstance(val, dict):
            raise _bad("glb_corrupt", f"accessor {index} sparse indices/values are not objects")
        component = idx.get("componentType")
        idx_dtype = _COMPONENTS.get(component) if isinstance(component, int) else None
        if idx_dtype is None or np.dtype(idx_dtype).kind != "u":
            raise _bad("glb_corrupt", f"accessor {index} sparse indices have a bad componentType")
        rows = self._strided(idx.get("bufferView"), _int(idx.get("byteOffset", 0)), n, idx_dtype, 1,
                             f"accessor {index} sparse indices")[:, 0].astype(np.int64)
        values = self._strided(val.get("bufferView"), _int(val.get("byteOffset", 0)), n, dtype, width,
                               f"accessor {index} sparse values")
        if n and (rows.max() >= len(out)):
            raise _bad("glb_index_out_of_range", f"accessor {index} sparse index {int(rows.max())} >= count {len(out)}")
        out = out.copy()
        out[rows] = values
        return out


def _int(value) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _bad("glb_corrupt", f"expected an integer in the glTF JSON, got {value!r}")
    return value


def _accessor_format(acc: dict, index) -> tuple[type, int]:
    component, kind = acc.get("componentType"), acc.get("type")
    dtype = _COMPONENTS.get(component) if isinstance(component, int) else None
    width = _WIDTH.get(kind) if isinstance(kind, str) else None
    if dtype is None or width is None:
        raise _bad("glb_corrupt", f"accessor {index} has componentType {component!r} / type {kind!r}")
    if acc.get("type") in ("MAT2", "MAT3") and np.dtype(dtype).itemsize < 4:
        raise _bad("glb_unsupported", f"accessor {index}: padded {acc['type']} of 1- or 2-byte components")
    return dtype, width


def _to_numeric(raw: np.ndarray, acc: dict) -> np.ndarray:
    if raw.dtype.kind == "f":
        return raw.astype(np.float64)
    if acc.get("normalized"):
        info = np.iinfo(raw.dtype)
        return np.maximum(raw.astype(np.float64) / info.max, -1.0)
    return raw.astype(np.int64)


def _safe_join(base_dir: str | None, uri: str) -> str:
    if base_dir is None:
        raise _bad("glb_unsupported", f"external file {uri!r} cannot be resolved when reading from bytes")
    from urllib.parse import unquote
    root = os.path.realpath(base_dir)
    path = os.path.realpath(os.path.join(root, unquote(uri)))
    if os.path.commonpath([root, path]) != root:
        raise _bad("glb_unsupported", f"external file {uri!r} lies outside the file's folder")
    return path


def _load_uri(uri: str, base_dir: str | None) -> bytes:
    if uri.startswith("data:"):
        head, _, payload = uri.partition(",")
        if not head.endswith(";base64"):
            raise _bad("glb_unsupported", "only base64 data URIs are supported")
        try:
            return base64.b64decode(payload, validate=True)
        except (binascii.Error, ValueError) as e:
            raise _bad("glb_corrupt", f"bad base64 data URI: {e}") from None
    try:
        with open(_safe_join(base_dir, uri), "rb") as f:
            return f.read()
    except OSError as e:
        raise _bad("glb_corrupt", f"external file {uri!r} cannot be read: {e.strerror}") from None


def split_gltf(data: bytes) -> tuple[dict, bytes | None]:
    """(JSON header, BIN chunk or None) of GLB bytes, or (header, None) of glTF JSON bytes; checks the
    container, the JSON, the asset version and the required extensions."""
    if not data:
        raise _bad("mesh_empty", "the file is empty (0 bytes)")
    binary = None
    if data[:4] == _GLB_MAGIC:
        if len(data) < 20:
            raise _bad("glb_corrupt", f"GLB is truncated ({len(data)} bytes, the header needs 20)")
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise _bad("glb_unsupported" if version == 1 else "glb_corrupt",
                       f"GLB container version {version} (only 2 is read)")
        if length > len(data):
            raise _bad("glb_corrupt", f"GLB is truncated: header says {length} bytes, file has {len(data)}")
        chunks, pos = [], 12
        while pos + 8 <= length:
            size, kind = struct.unpack_from("<II", data, pos)
            if pos + 8 + size > length:
                raise _bad("glb_corrupt", f"GLB chunk at byte {pos} runs past the end of the file")
            chunks.append((kind, data[pos + 8:pos + 8 + size]))
            pos += 8 + size
        if not chunks or chunks[0][0] != _JSON_CHUNK:
            raise _bad("glb_corrupt", "the first GLB chunk is not JSON")
        text = chunks[0][1]
        binary = next((c for k, c in chunks[1:] if k == _BIN_CHUNK), None)
    elif data.lstrip(b"\xef\xbb\xbf \t\r\n")[:1] == b"{":
        text = data
    else:
        raise _bad("unsupported_format", "not a glTF file (no GLB magic, no JSON object)")
    try:
        header = json.loads(text.decode("utf-8-sig") if isinstance(text, bytes) else text)
    except (ValueError, UnicodeDecodeError) as e:
        raise _bad("glb_corrupt", f"the glTF JSON cannot be parsed: {e}") from None
    if not isinstance(header, dict):
        raise _bad("glb_corrupt", "the glTF JSON is not an object")
    asset = header.get("asset")
    version = str(asset.get("version", "")) if isinstance(asset, dict) else ""
    if not version.startswith("2"):
        raise _bad("glb_unsupported", f"glTF asset version {version or 'missing'} (only 2.x is read)")
    required = header.get("extensionsRequired", [])
    if not isinstance(required, list) or not all(isinstance(e, str) for e in required):
        raise _bad("glb_corrupt", "extensionsRequired is not a list of names")
    unknown = sorted(set(required) - _KNOWN_EXTENSIONS)
    if unknown:
        raise _bad("glb_unsupported", f"the file requires glTF extensions we do not read: {unknown}")
    return header, binary


def _parse(data: bytes, base_dir: str | None) -> _Document:
    """The document of GLB/glTF bytes with its buffers loaded (external files only from ``base_dir``)."""
    header, binary = split_gltf(data)
    doc = _Document(header, [])
    for i, buf in enumerate(doc.items("buffers")):
        if not isinstance(buf, dict):
            raise _bad("glb_corrupt", f"buffers[{i}] is not an object")
        if "uri" in buf:
            blob = _load_uri(str(buf["uri"]), base_dir)
        elif i == 0 and binary is not None:
            blob = binary
        else:
            raise _bad("glb_corrupt", f"buffer {i} has no uri and no GLB BIN chunk")
        if len(blob) < _int(buf.get("byteLength", 0)):
            raise _bad("glb_corrupt", f"buffer {i} has {len(blob)} bytes, byteLength says {buf['byteLength']}")
        doc.buffers.append(blob)
    return doc


# ---------------------------------------------------------------------------------------------- node tree


def _numbers(node: dict, key: str, n: int, index: int) -> np.ndarray:
    try:
        value = np.asarray(node[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise _bad("glb_corrupt", f"node {index} {key} is not a list of numbers") from None
    if value.shape != (n,) or not np.all(np.isfinite(value)):
        raise _bad("glb_corrupt", f"node {index} {key} must be {n} finite numbers")
    return value


def _trs(node: dict, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Default (translation (3,), rotation xyzw (4,), scale (3,)) of a node without ``matrix``."""
    t = _numbers(node, "translation", 3, index) if "translation" in node else np.zeros(3)
    r = _numbers(node, "rotation", 4, index) if "rotation" in node else np.array([0.0, 0.0, 0.0, 1.0])
    s = _numbers(node, "scale", 3, index) if "scale" in node else np.ones(3)
    if np.linalg.norm(r) < 1e-12:
        raise _bad("glb_corrupt", f"node {index} has a zero rotation quaternion")
    return t, r, s


def _compose(t: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(..., 3) translation, (..., 4) xyzw rotation, (..., 3) scale -> (..., 4, 4) T @ R @ S."""
    shape = t.shape[:-1]
    m = np.zeros(shape + (4, 4))
    rot = Rotation.from_quat(r.reshape(-1, 4)).as_matrix().reshape(shape + (3, 3))
    m[..., :3, :3] = rot * s[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def _local_matrix(node: dict, index: int) -> np.ndarray:
    if "matrix" in node:
        return _numbers(node, "matrix", 16, index).reshape(4, 4).T
    return _compose(*_trs(node, index))


class _Tree:
    """Parents and a parents-first order of all nodes; rejects nodes with two parents and cycles."""

    def __init__(self, doc: _Document):
        nodes = doc.items("nodes")
        n = len(nodes)
        self.parent = np.full(n, -1, dtype=np.int64)
        for i in range(n):
            node = doc.get("nodes", i)
            children = node.get("children", [])
            if not isinstance(children, list):
                raise _bad("glb_corrupt", f"node {i} children is not a list")
            for c in children:
                doc.get("nodes", c)
                if self.parent[c] >= 0 or c == i:
                    raise _bad("glb_corrupt", f"node {c} has more than one parent or is its own child")
                self.parent[c] = i
        self.order = [i for i in range(n) if self.parent[i] < 0]
        for i in self.order:
            self.order.extend(doc.get("nodes", i).get("children", []))
        if len(self.order) != n:
            raise _bad("glb_corrupt", "the node hierarchy has a cycle")
        self.local = np.stack([_local_matrix(doc.get("nodes", i), i) for i in range(n)]) if n else np.zeros((0, 4, 4))

    def ancestors(self, i: int) -> list[int]:
        out = []
        while self.parent[i] >= 0:
            i = int(self.parent[i])
            out.append(i)
        return out

    def world(self, local: np.ndarray) -> np.ndarray:
        """(..., N, 4, 4) local matrices -> (..., N, 4, 4) world matrices."""
        world = np.empty_like(local)
        for i in self.order:
            p = self.parent[i]
            world[..., i, :, :] = local[..., i, :, :] if p < 0 else world[..., p, :, :] @ local[..., i, :, :]
        return world


def _invert(m: np.ndarray, what: str) -> np.ndarray:
    try:
        inv = np.linalg.inv(m)
    except np.linalg.LinAlgError:
        raise _bad("glb_corrupt", f"{what} is not invertible") from None
    if not np.all(np.isfinite(inv)):
        raise _bad("glb_corrupt", f"{what} is not invertible")
    return inv


# ---------------------------------------------------------------------------------------------- primitives


def _draco_attributes(doc: _Document, prim: dict, ext: dict) -> tuple[dict[str, np.ndarray], np.ndarray]:
    try:
        import DracoPy
    except ImportError:
        raise _bad("glb_unsupported", "Draco-compressed mesh, and DracoPy is not installed") from None
    try:
        decoded = DracoPy.decode(doc.view_bytes(ext.get("bufferView")))
    except AssetError:
        raise
    except Exception as e:
        raise _bad("glb_corrupt", f"Draco data cannot be decoded: {e}") from None
    by_id = {a["unique_id"]: a["data"] for a in decoded.attributes}
    out = {}
    for name, uid in dict(ext.get("attributes", {})).items():
        if uid not in by_id:
            raise _bad("glb_corrupt", f"Draco attribute {name} (id {uid}) is missing from the compressed data")
        data = np.asarray(by_id[uid])
        acc_index = prim["attributes"].get(name)
        acc = doc.get("accessors", acc_index) if acc_index is not None else {}
        out[name] = _to_numeric(data.reshape(len(data), -1), acc)
    return out, np.asarray(decoded.faces, dtype=np.int64).reshape(-1, 3)


def _triangles(mode: int, idx: np.ndarray) -> np.ndarray:
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if len(idx) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    k = np.arange(len(idx) - 2)
    if mode == 5:  # strip: flip every other triangle to keep the winding
        tri = np.stack([idx[k], idx[k + 1], idx[k + 2]], axis=1)
        tri[1::2] = tri[1::2][:, [1, 0, 2]]
        return tri
    return np.stack([np.full(len(k), idx[0]), idx[k + 1], idx[k + 2]], axis=1)  # fan


def _primitive(doc: _Document, prim: dict, where: str) -> dict[str, np.ndarray] | None:
    """Attribute arrays of one primitive plus ``faces`` (F, 3); None for point and line primitives."""
    if not isinstance(prim, dict) or not isinstance(prim.get("attributes"), dict):
        raise _bad("glb_corrupt", f"{where} has no attributes object")
    mode = prim.get("mode", 4)
    if mode not in (4, 5, 6):
        return None
    ext = (prim.get("extensions") or {}).get("KHR_draco_mesh_compression")
    if ext is not None:
        arrays, faces = _draco_attributes(doc, prim, ext)
        for name, acc in prim["attributes"].items():
            if name not in arrays:
                arrays[name] = doc.accessor(acc)
    else:
        arrays = {name: doc.accessor(acc) for name, acc in prim["attributes"].items()}
        if "POSITION" not in arrays:
            raise _bad("glb_corrupt", f"{where} has no POSITION")
        n = len(arrays["POSITION"])
        idx = doc.accessor(prim["indices"])[:, 0] if "indices" in prim else np.arange(n, dtype=np.int64)
        faces = _triangles(mode, idx.astype(np.int64))
    if "POSITION" not in arrays or arrays["POSITION"].shape[1] != 3:
        raise _bad("glb_corrupt", f"{where} POSITION is missing or not VEC3")
    n = len(arrays["POSITION"])
    for name, a in arrays.items():
        if len(a) != n:
            raise _bad("glb_corrupt", f"{where} attribute {name} has {len(a)} items for {n} positions")
    if len(faces) and (faces.min() < 0 or faces.max() >= n):
        raise _bad("glb_index_out_of_range", f"{where} indices reach vertex {int(faces.max())} of {n}")
    if not np.all(np.isfinite(arrays["POSITION"])):
        raise _bad("mesh_non_finite", f"{where} has NaN or Inf vertex positions")
    arrays["faces"] = faces
    return arrays


def _skin_weights(arrays: dict[str, np.ndarray], skin_joints: list[int], columns: np.ndarray, J: int,
                  where: str) -> np.ndarray:
    """(n, J) raw weights of a primitive from JOINTS_k / WEIGHTS_k, joint indices mapped to rig columns."""
    n = len(arrays["POSITION"])
    W = np.zeros((n, J))
    k = 0
    while f"JOINTS_{k}" in arrays and f"WEIGHTS_{k}" in arrays:
        js, ws = arrays[f"JOINTS_{k}"], arrays[f"WEIGHTS_{k}"]
        if js.dtype.kind == "f":
            js = np.rint(js).astype(np.int64)
        if js.shape != ws.shape:
            raise _bad("glb_corrupt", f"{where} JOINTS_{k} and WEIGHTS_{k} have shapes {js.shape} and {ws.shape}")
        if len(js) and (js.min() < 0 or js.max() >= len(skin_joints)):
            raise _bad("glb_index_out_of_range",
                       f"{where} JOINTS_{k} uses joint {int(js.max())} of a {len(skin_joints)}-joint skin")
        ws = np.where(np.isfinite(ws) & (ws > 0), ws, 0.0)
        np.add.at(W, (np.repeat(np.arange(n), js.shape[1]), columns[js].reshape(-1)), ws.reshape(-1))
        k += 1
    if k == 0:
        raise _bad("glb_corrupt", f"{where} is skinned but has no JOINTS_0/WEIGHTS_0")
    return W


# ---------------------------------------------------------------------------------------------- reading



@dataclass
class _Part:
    """One primitive on its way into the merged mesh: vertices (n, 3) and normals (n, 3) already in the rest
    frame, faces (f, 3) local to the part, uv (n, 2), RGBA uint8 colors (n, 4) (used without a material),
    glTF material index per face (f,) (-1: none), weights (n, J); the optional ones may be None."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    uv: np.ndarray | None
    colors: np.ndarray | None
    material: np.ndarray
    weights: np.ndarray


def _unique_names(names: list[str]) -> list[str]:
    out, taken = [], set()
    for n in names:
        cand, k = n, 2
        while cand in taken:
            cand, k = f"{n}_{k}", k + 1
        taken.add(cand)
        out.append(cand)
    return out


def _scene_nodes(doc: _Document, tree: _Tree) -> list[int]:
    """Nodes of the default scene (every node when the file has no scenes), sorted by index."""
    if not doc.items("scenes"):
        return list(range(len(tree.parent)))
    roots = doc.get("scenes", doc.header.get("scene", 0)).get("nodes", [])
    if not isinstance(roots, list):
        raise _bad("glb_corrupt", "scene nodes is not a list")
    out = list(roots)
    for i in out:
        out.extend(doc.get("nodes", i).get("children", []))
    return sorted(set(out))


def _transform(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(4, 4) or (n, 4, 4) matrices applied to (n, 3) points."""
    if m.ndim == 2:
        return points @ m[:3, :3].T + m[:3, 3]
    return np.einsum("nab,nb->na", m[:, :3, :3], points) + m[:, :3, 3]


def _normals_through(m: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Normals (n, 3) through the inverse transpose of the linear part of (4, 4) or (n, 4, 4) ``m``, unit length."""
    inv = np.linalg.pinv(m[..., :3, :3])  # a zero scale somewhere flattens the mesh but must not fail
    n = normals @ inv if m.ndim == 2 else np.einsum("nb,nba->na", normals, inv)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _material(doc: _Document, prim: dict) -> int:
    """A primitive's checked material index, -1 for none."""
    material = prim.get("material")
    if material is None:
        return -1
    doc.get("materials", material)
    return material


def _mesh_primitives(doc: _Document, node_index: int) -> list[dict[str, np.ndarray]]:
    """Triangle primitives of a node's mesh (attribute arrays, ``faces``, per-face ``material`` index or -1);
    primitives sharing their POSITION accessor (and agreeing on their other attributes) come as one entry."""
    node = doc.get("nodes", node_index)
    mesh = doc.get("meshes", node["mesh"])
    prims = mesh.get("primitives", [])
    if not isinstance(prims, list):
        raise _bad("glb_corrupt", f"mesh {node['mesh']} primitives is not a list")
    out, groups = [], []  # groups: (attribute accessors read so far, arrays) of parts that may take more faces
    for k, prim in enumerate(prims):
        where = f"mesh {node['mesh']} primitive {k}"
        # primitives that use the same POSITION accessor (and no other accessor for an attribute they both have),
        # as glb_writer writes one per material, are one part: its vertices are read once, its faces keep materials
        attrs = prim.get("attributes") if isinstance(prim, dict) else None
        groupable = isinstance(attrs, dict) and "extensions" not in prim and prim.get("mode", 4) in (4, 5, 6)
        group = next((g for g in groups if groupable and g[0].get("POSITION") == attrs.get("POSITION")
                      and all(g[0].get(a, acc) == acc for a, acc in attrs.items())), None)
        if group is not None:
            known, arrays = group
            n = len(arrays["POSITION"])
            for name, acc in attrs.items():
                if name not in known:
                    arrays[name] = doc.accessor(acc)
                    known[name] = acc
                    if len(arrays[name]) != n:
                        raise _bad("glb_corrupt", f"{where} attribute {name} has {len(arrays[name])} items for {n}"
                                   " positions")
            idx = doc.accessor(prim["indices"])[:, 0] if "indices" in prim else np.arange(n, dtype=np.int64)
            faces = _triangles(prim.get("mode", 4), idx.astype(np.int64))
            if len(faces) and (faces.min() < 0 or faces.max() >= n):
                raise _bad("glb_index_out_of_range", f"{where} indices reach vertex {int(faces.max())} of {n}")
            arrays["faces"] = np.concatenate([arrays["faces"], faces])
            arrays["material"] = np.concatenate([arrays["material"], np.full(len(faces), _material(doc, prim))])
            continue
        arrays = _primitive(doc, prim, where)
        if arrays is not None:
            arrays["material"] = np.full(len(arrays["faces"]), _material(doc, prim), np.int64)
            out.append(arrays)
            if groupable:
                groups.append((dict(attrs), arrays))
    return out


def _part(arrays: dict[str, np.ndarray], rest: np.ndarray, weights: np.ndarray) -> _Part:
    """Place a primitive in the rest frame with per-vertex (n, 4, 4) or shared (4, 4) ``rest`` matrices."""
    normals = arrays.get("NORMAL")
    uv = arrays.get("TEXCOORD_0")
    colors = arrays.get("COLOR_0")
    if colors is not None and colors.shape[1] in (3, 4):
        colors = np.clip(np.rint(colors * 255 if colors.dtype.kind == "f" else colors), 0, 255).astype(np.uint8)
        colors = np.column_stack([colors, np.full(len(colors), 255, np.uint8)]) if colors.shape[1] == 3 else colors
    else:
        colors = None
    return _Part(_transform(rest, arrays["POSITION"]), arrays["faces"],
                 None if normals is None or normals.shape[1] != 3 else _normals_through(rest, normals),
                 None if uv is None or uv.shape[1] != 2 else uv, colors, arrays["material"], weights)


def _rig_tree(tree: _Tree, joint_nodes: list[int], notes: list[str]) -> tuple[np.ndarray, int | None]:
    """Parents (J,) over ``joint_nodes`` (nearest joint ancestor, -1 for roots) and the node to add as the rig
    root when several joints are roots (None when one root joint suffices); see the module doc."""
    column = {j: c for c, j in enumerate(joint_nodes)}
    chains = [tree.ancestors(j) for j in joint_nodes]
    parents = np.array([next((column[a] for a in chain if a in column), -1) for chain in chains], dtype=np.int64)
    roots = np.nonzero(parents < 0)[0]
    if len(roots) == 1:
        return parents, None
    common = [a for a in chains[roots[0]] if all(a in chains[r] for r in roots[1:])]
    if common:
        notes.append(f"{len(roots)} root joints; their common ancestor node {common[0]} became the rig root")
        return parents, common[0]
    size = np.zeros(len(joint_nodes), dtype=np.int64)
    for c in range(len(joint_nodes)):
        a = c
        while a >= 0:
            size[a] += 1
            a = parents[a]
    main = int(roots[np.argmax(size[roots])])
    parents[[r for r in roots if r != main]] = main
    notes.append(f"{len(roots)} root joints without a common ancestor; {joint_nodes[main]} became the rig root")
    return parents, None


def _rigid_parts(doc: _Document, tree: _Tree, world: np.ndarray, in_scene: list[int], column: dict[int, int],
                 bind: dict[int, np.ndarray], J: int, notes: list[str]) -> tuple[list[_Part], list[str]]:
    """Unskinned mesh nodes under a joint, bound rigidly to it at the bind pose; names of the others."""
    parts, skipped = [], []
    for i in in_scene:
        node = doc.get("nodes", i)
        if "mesh" not in node or "skin" in node:
            continue
        joint = next((a for a in tree.ancestors(i) if a in column), None)
        name = str(node.get("name") or f"node{i}")
        if joint is None:
            skipped.append(name)
            continue
        rest = bind[joint] @ _invert(world[joint], f"the world matrix of node {joint}") @ world[i]
        for arrays in _mesh_primitives(doc, i):
            W = np.zeros((len(arrays["POSITION"]), J))
            W[:, column[joint]] = 1.0
            parts.append(_part(arrays, rest, W))
        notes.append(f"unskinned mesh {name!r} is bound rigidly to joint node {joint}")
    if skipped:
        notes.append(f"static meshes outside the skeleton were left out: {skipped}")
    return parts, skipped


def _materials(doc: _Document, base_dir: str | None) -> list:
    """trimesh PBR materials of the file, images resolved only from the file itself or next to it."""
    from trimesh.exchange.gltf import _parse_materials  # the glTF material parser trimesh itself uses

    views = [doc.view_bytes(i) for i in range(len(doc.items("bufferViews")))]
    external = {}
    for img in doc.items("images"):
        uri = img.get("uri") if isinstance(img, dict) else None
        if isinstance(uri, str) and not uri.startswith("data:"):
            try:
                external[uri] = _load_uri(uri, base_dir)
            except AssetError:
                pass  # a missing texture image leaves the material untextured
    try:
        return _parse_materials(doc.header, views=views, resolver=external)
    except Exception:  # broken material JSON only costs the looks, never the geometry
        return []


def _merge(doc: _Document, parts: list[_Part], base_dir: str | None) -> tuple[trimesh.Trimesh, np.ndarray]:
    """One Trimesh of all parts (vertices in part order) and the stacked (V, J) raw weights. Parts keep their own
    material (see :func:`services.assets.visuals.merge_meshes`): several materials give a ``MultiMaterial`` with
    ``face_materials``; a part with vertex colours but no material gets a plain material of its mean colour when
    other parts have materials, and without any material the colours stay ``ColorVisuals``."""
    if not parts:
        raise _bad("mesh_empty", "the glTF file has no triangle primitives to read")
    materials = _materials(doc, base_dir) if any((p.material >= 0).any() for p in parts) else []
    plain = None
    meshes = []
    for p in parts:
        visual = None if p.colors is None else trimesh.visual.ColorVisuals(vertex_colors=p.colors)
        fm = np.where(p.material < len(materials), p.material, -1)  # materials that failed to parse: none
        used = np.unique(fm)
        if (used >= 0).any():
            uv = None if p.uv is None else np.column_stack([p.uv[:, 0], 1.0 - p.uv[:, 1]])  # glTF v points down
            if len(used) == 1:
                visual = trimesh.visual.TextureVisuals(uv=uv, material=materials[used[0]])
            else:  # primitives sharing their vertices, with different materials
                if plain is None and used[0] < 0:
                    plain = default_material()
                chosen = [plain if m < 0 else materials[m] for m in used]
                visual = trimesh.visual.TextureVisuals(uv=uv, material=MultiMaterial(chosen),
                                                       face_materials=np.searchsorted(used, fm))
        meshes.append(trimesh.Trimesh(p.vertices, p.faces, vertex_normals=p.normals, visual=visual, process=False))
    mesh = merge_meshes(meshes)  # one material per primitive kept (a MultiMaterial when they differ)
    weights = np.concatenate([p.weights for p in parts])
    if len(mesh.vertices) == 0:
        raise _bad("mesh_empty", "the glTF meshes have no vertices")
    return mesh, weights


def _read_source(source: str | os.PathLike | bytes) -> tuple[bytes, str | None]:
    """(file bytes, folder for external files or None) of a path or of bytes."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source), None
    path = os.fspath(source)
    try:
        with open(path, "rb") as f:
            return f.read(), os.path.dirname(os.path.abspath(path))
    except OSError as e:
        raise _bad("mesh_unreadable", f"cannot read {path!r}: {e.strerror}") from None


def read_mesh(source: str | os.PathLike | bytes) -> trimesh.Trimesh:
    """Every triangle mesh of the default scene (skinned or not) at its node's world transform, merged into one
    Trimesh with UVs and materials, ignoring skins and animation. Vertices (V, 3) come in node-index order, then
    primitive order."""
    data, base_dir = _read_source(source)
    doc = _parse(data, base_dir)
    tree = _Tree(doc)
    world = tree.world(tree.local)
    parts = [_part(arrays, world[i], np.zeros((len(arrays["POSITION"]), 0)))
             for i in _scene_nodes(doc, tree) if "mesh" in doc.get("nodes", i)
             for arrays in _mesh_primitives(doc, i)]
    return _merge(doc, parts, base_dir)[0]


def read_skinned(source: str | os.PathLike | bytes, fps: float = 30.0, load_clips: bool = True) -> SkinnedAsset:
    """Read a skinned glTF/GLB (path or bytes): bind-pose mesh, Rig (weights (V, J)) and clips sampled at ``fps``
    (none with ``load_clips=False``; the mesh and rig do not depend on the clips).

    See the module docstring for the frames and for the merge, weight and root policies.
    """
    if not fps > 0:
        raise ValueError("fps must be positive")
    data, base_dir = _read_source(source)
    doc = _parse(data, base_dir)
    tree = _Tree(doc)
    world = tree.world(tree.local)
    in_scene = _scene_nodes(doc, tree)
    notes: list[str] = []

    bindings = []  # (mesh node, skin joint nodes, bind matrices (n, 4, 4), primitives)
    for i in in_scene:
        node = doc.get("nodes", i)
        if "mesh" in node and "skin" in node:
            joints, binds = _skin_binds(doc, node["skin"], world[i])
            bindings.append((i, joints, binds, _mesh_primitives(doc, i)))
    if not bindings:
        raise _bad("glb_no_skin", "the file has no skinned mesh node in its scene")

    joint_nodes: list[int] = []
    for _, joints, _, _ in bindings:
        joint_nodes.extend(j for j in joints if j not in joint_nodes)
    bind: dict[int, np.ndarray] = {}
    sizes = [sum(len(p["POSITION"]) for p in prims) for _, _, _, prims in bindings]
    for b in np.argsort(sizes, kind="stable")[::-1]:  # the largest binding first: the main bind pose
        for j, m in zip(bindings[b][1], bindings[b][2]):
            bind.setdefault(j, m)

    parents, extra_root = _rig_tree(tree, joint_nodes, notes)
    if extra_root is not None:
        joint_nodes.insert(0, extra_root)
        parents = np.concatenate([[-1], np.where(parents < 0, 0, parents + 1)])
        bind[extra_root] = world[extra_root]
    column = {j: c for c, j in enumerate(joint_nodes)}
    J = len(joint_nodes)

    parts: list[_Part] = []
    for i, joints, binds, prims in bindings:
        columns = np.array([column[j] for j in joints])
        moves = np.broadcast_to(np.eye(4), (J, 4, 4)).copy()
        moves[columns] = np.stack([bind[j] for j in joints]) @ _invert(binds, "a bind matrix")
        scale = max(1.0, float(np.abs(binds[:, :3, 3]).max()))
        repose = not np.allclose(moves[columns], np.eye(4), atol=1e-6 * scale)
        if repose:
            notes.append(f"mesh node {i} was bound in another pose and was moved into the main bind pose")
        for k, arrays in enumerate(prims):
            W = _skin_weights(arrays, joints, columns, J, f"mesh node {i} primitive {k}")
            rest = world[i]
            if repose:
                Wn = W / np.maximum(W.sum(axis=1, keepdims=True), 1e-12)
                rest = np.einsum("vj,jab->vab", Wn, moves) @ world[i]
            parts.append(_part(arrays, rest, W))
    rigid, skipped = _rigid_parts(doc, tree, world, in_scene, column, bind, J, notes)
    mesh, weights = _merge(doc, parts + rigid, base_dir)

    unweighted = weights.sum(axis=1) <= 0
    if unweighted.any():
        weights[unweighted, parents.tolist().index(-1)] = 1.0
        notes.append(f"{int(unweighted.sum())} vertices had no skin weight and were bound to the root joint")
    weights /= weights.sum(axis=1, keepdims=True)

    order = _parents_first(parents)
    new_index = np.empty(J, dtype=np.int64)
    new_index[order] = np.arange(J)
    parents = np.array([-1 if parents[j] < 0 else new_index[parents[j]] for j in order], dtype=np.int64)
    joint_nodes = [joint_nodes[j] for j in order]
    binds = np.stack([bind[j] for j in joint_nodes])
    names = _unique_names([str(doc.get("nodes", j).get("name") or f"node{j}") for j in joint_nodes])
    try:
        rig = Rig(binds[:, :3, 3], parents, names, weights[:, order],
                  {"source": "gltf"}).validate(num_vertices=len(mesh.vertices))
    except RigError as e:
        raise _bad("glb_corrupt", f"the file's skeleton does not make a valid rig: {e}") from None
    clips = _sample_clips(doc, tree, joint_nodes, binds, fps) if load_clips else []
    info = doc.header.get("asset")
    extras = info.get("extras") if isinstance(info, dict) else None
    return SkinnedAsset(mesh, rig, clips, np.asarray(joint_nodes, dtype=np.int64), skipped, notes,
                        extras if isinstance(extras, dict) else {})


def _parents_first(parents: np.ndarray) -> list[int]:
    """Breadth-first order from the single root of a parents array (-1 = root): skins may list children first."""
    kids: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            kids[p].append(j)
    order = [int(np.nonzero(parents < 0)[0][0])]
    for j in order:
        order.extend(kids[j])
    return order


def _skin_binds(doc: _Document, skin_index, mesh_world: np.ndarray) -> tuple[list[int], np.ndarray]:
    """Joint nodes of a skin and their bind matrices ``mesh_world @ inv(IBM)`` (n, 4, 4)."""
    skin = doc.get("skins", skin_index)
    joints = skin.get("joints")
    if not isinstance(joints, list) or not joints:
        raise _bad("glb_corrupt", f"skin {skin_index} has no joints")
    for j in joints:
        doc.get("nodes", j)
    if len(set(joints)) != len(joints):
        raise _bad("glb_corrupt", f"skin {skin_index} lists a joint twice")
    if "inverseBindMatrices" in skin:
        ibm = doc.accessor(skin["inverseBindMatrices"])
        if ibm.shape != (len(joints), 16):
            raise _bad("glb_corrupt",
                       f"skin {skin_index} has {len(ibm)} inverse bind matrices for {len(joints)} joints")
        ibm = ibm.reshape(-1, 4, 4).transpose(0, 2, 1)
    else:
        ibm = np.broadcast_to(np.eye(4), (len(joints), 4, 4))
    if not np.all(np.isfinite(ibm)):
        raise _bad("glb_corrupt", f"skin {skin_index} has non-finite inverse bind matrices")
    return joints, mesh_world @ _invert(ibm, f"an inverse bind matrix of skin {skin_index}")


# ---------------------------------------------------------------------------------------------- animation


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(n, 4) xyzw quaternions, (n,) fractions -> (n, 4) unit quaternions on the shorter arc."""
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    a = np.where(small, 1 - s, np.sin((1 - s) * theta) / sin)
    b = np.where(small, s, np.sin(s * theta) / sin)
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _interpolate(times: np.ndarray, values: np.ndarray, mode: str, t: np.ndarray, rotation: bool) -> np.ndarray:
    """Sample one glTF sampler: keys ``times`` (n,), ``values`` (n, w) or (3n, w) for CUBICSPLINE, at ``t`` (T,)."""
    n = len(times)
    if mode == "CUBICSPLINE":
        values = values.reshape(n, 3, -1)
        a, v, b = values[:, 0], values[:, 1], values[:, 2]
    else:
        v = values
    if n == 1:
        out = np.repeat(v[:1], len(t), axis=0)
    else:
        snap = 8 * np.finfo(np.float32).eps * max(1.0, float(abs(times[-1])))  # key times are often float32
        i = np.clip(np.searchsorted(times, t + snap, side="right") - 1, 0, n - 2)
        dt = times[i + 1] - times[i]
        s = np.clip(np.where(dt > 0, (t - times[i]) / np.where(dt > 0, dt, 1.0), 0.0), 0.0, 1.0)
        if mode == "STEP":
            out = v[np.clip(np.searchsorted(times, t + snap, side="right") - 1, 0, n - 1)]
        elif mode == "CUBICSPLINE":
            s2, s3 = s * s, s * s * s
            h = [2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2]
            out = (h[0][:, None] * v[i] + (h[1] * dt)[:, None] * b[i] + h[2][:, None] * v[i + 1]
                   + (h[3] * dt)[:, None] * a[i + 1])
        elif rotation:
            out = _slerp(v[i], v[i + 1], s)
        else:
            out = v[i] + s[:, None] * (v[i + 1] - v[i])
    if rotation:
        norm = np.linalg.norm(out, axis=1, keepdims=True)
        if (norm < 1e-12).any():
            raise _bad("glb_corrupt", "an animation rotation is a zero quaternion")
        out = out / norm
    return out


def _sample_clips(doc: _Document, tree: _Tree, joint_nodes: list[int], binds: np.ndarray, fps: float) -> list[Clip]:
    """Every animation of the file sampled from t = 0 to its last key at ``fps``, as skinning matrices."""
    inv_binds = _invert(binds, "a bind matrix")
    widths = {"translation": 3, "rotation": 4, "scale": 3}
    clips = []
    names = _unique_names([str(a.get("name") or f"clip{k}") if isinstance(a, dict) else f"clip{k}"
                           for k, a in enumerate(doc.items("animations"))])
    for k in range(len(names)):
        anim = doc.get("animations", k)
        channels, samplers = anim.get("channels", []), anim.get("samplers", [])
        if not isinstance(channels, list) or not isinstance(samplers, list):
            raise _bad("glb_corrupt", f"animation {k} channels/samplers are not lists")
        keyed = []
        for c, ch in enumerate(channels):
            target = ch.get("target") if isinstance(ch, dict) else None
            if not isinstance(target, dict):
                raise _bad("glb_corrupt", f"animation {k} channel {c} has no target object")
            path = target.get("path")
            if "node" not in target or not isinstance(path, str) or path not in widths:
                continue  # morph weights and extension targets move nothing in the skeleton
            node = target["node"]
            doc.get("nodes", node)
            s = ch.get("sampler")
            if not isinstance(s, int) or not 0 <= s < len(samplers) or not isinstance(samplers[s], dict):
                raise _bad("glb_index_out_of_range", f"animation {k} channel {c} names sampler {s!r}")
            sampler = samplers[s]
            mode = sampler.get("interpolation", "LINEAR")
            if mode not in ("LINEAR", "STEP", "CUBICSPLINE"):
                raise _bad("glb_corrupt", f"animation {k} sampler {s} has interpolation {mode!r}")
            times = doc.accessor(sampler.get("input"))[:, 0]
            values = doc.accessor(sampler.get("output"))
            if len(times) == 0 or not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
                raise _bad("glb_corrupt", f"animation {k} sampler {s} key times are empty, non-finite or decreasing")
            expected = len(times) * (3 if mode == "CUBICSPLINE" else 1)
            if values.shape != (expected, widths[path]) or not np.all(np.isfinite(values)):
                raise _bad("glb_corrupt", f"animation {k} sampler {s} output has shape {values.shape}, "
                                          f"expected ({expected}, {widths[path]}) finite values")
            if path == "rotation" and (np.linalg.norm(values, axis=1) < 1e-12).any():
                raise _bad("glb_corrupt", f"animation {k} sampler {s} has a zero rotation quaternion")
            if "matrix" in doc.get("nodes", node):
                raise _bad("glb_unsupported", f"animation {k} animates node {node}, which has a matrix")
            keyed.append((node, path, times, values, mode))
        duration = max((float(times[-1]) for _, _, times, _, _ in keyed), default=0.0)
        if duration * fps > _MAX_FRAMES:
            raise _bad("glb_unsupported",
                       f"animation {k} lasts {duration:.6g} s, more than {_MAX_FRAMES} frames at {fps} fps")
        t = np.arange(int(np.floor(duration * fps + 1e-6)) + 1) / fps
        local = np.broadcast_to(tree.local, (len(t),) + tree.local.shape).copy()
        trs = {}
        for node, path, times, values, mode in keyed:
            if node not in trs:
                t0, r0, s0 = _trs(doc.get("nodes", node), node)
                trs[node] = {"translation": np.tile(t0, (len(t), 1)), "rotation": np.tile(r0, (len(t), 1)),
                             "scale": np.tile(s0, (len(t), 1))}
            trs[node][path] = _interpolate(times, values, mode, t, path == "rotation")
        for node, v in trs.items():
            local[:, node] = _compose(v["translation"], v["rotation"], v["scale"])
        world = tree.world(local)
        clips.append(Clip(names[k], fps, world[:, joint_nodes] @ inv_binds, duration))
    return clips


def skinning_to_motion(skinning: np.ndarray, rig: Rig, fps: float, name: str = "motion") -> Motion:
    """A :class:`Motion` for ``rig`` from (T, J, 4, 4) rest-to-posed skinning matrices (column order = rig joints).

    Global joint rotations are the rotation part (polar decomposition) of each matrix; local rotations are
    relative to the rig parent (identity rest rotations); the root translation is the posed root position minus
    the rest one. Exact when the matrices are rigid and every non-root joint keeps its rest offset from its
    parent; scale and translation of non-root joints are what the Motion cannot hold.
    """
    S = np.asarray(skinning, dtype=np.float64)
    if S.ndim != 4 or S.shape[1:] != (rig.num_joints, 4, 4):
        raise ValueError(f"skinning must be (T, {rig.num_joints}, 4, 4), got {S.shape}")
    U, _, Vt = np.linalg.svd(S[..., :3, :3])
    flip = np.linalg.det(U @ Vt) < 0
    U[flip, :, -1] *= -1
    R = U @ Vt
    local = R.copy()
    local[:, 1:] = np.swapaxes(R[:, rig.parents[1:]], -1, -2) @ R[:, 1:]
    T, J = S.shape[:2]
    q = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_quat().reshape(T, J, 4)
    for i in range(1, T):  # keep each joint's quaternion on one hemisphere over time
        q[i] *= np.where(np.sum(q[i] * q[i - 1], axis=-1, keepdims=True) < 0, -1.0, 1.0)
    root = rig.joints[0].astype(np.float64)
    root_translation = _transform(S[:, 0], np.broadcast_to(root, (T, 3))) - root
    return Motion(q, root_translation, fps, name)


def motion_drift(skinning: np.ndarray, rig: Rig, motion: Motion | None = None) -> np.ndarray:
    """(J,) worst distance over frames between each joint as the skinning matrices place it (``S_j(t) x_j``) and
    as forward kinematics of ``motion`` (default :func:`skinning_to_motion`) places it: what the Motion loses
    where the clip translates or scales non-root joints. ~0 (float precision) when the clip is representable."""
    import torch  # only this diagnostic needs torch; mesh loading (the API's upload check) stays light

    from services.rig.kinematics import forward_kinematics, quat_to_matrix

    S = np.asarray(skinning, dtype=np.float64)
    motion = motion or skinning_to_motion(S, rig, 30.0)
    joints = torch.as_tensor(rig.joints, dtype=torch.float64)
    _, fk = forward_kinematics(joints, rig.parents.tolist(),
                               quat_to_matrix(torch.as_tensor(motion.rotations, dtype=torch.float64)),
                               torch.as_tensor(motion.root_translation, dtype=torch.float64))
    target = np.einsum("tjab,jb->tja", S[..., :3, :3], rig.joints.astype(np.float64)) + S[..., :3, 3]
    return np.linalg.norm(fk.numpy() - target, axis=-1).max(axis=0)
