"""Load one triangle mesh from OBJ (+MTL/textures), GLB/glTF, PLY or STL, or a zip of one of them with the files it
refers to (services.assets.archive), with the format taken from the content.

:func:`load_mesh` is also the API's pre-acceptance check, so it rejects bad input early and cheaply: vertex and
face counts are read from headers / counted in the raw bytes before any parsing, and every failure is an
:class:`AssetError` with a stable code. Multi-mesh scenes are merged into one mesh with node transforms applied.
Skins and animations are not read here (see :mod:`services.assets.gltf_reader`).
"""
from __future__ import annotations

import io
import os
import re
import struct

import numpy as np
import trimesh

from services.assets.archive import ZIP_MAGIC, unpacked_model
from services.assets.errors import AssetError
from services.assets.gltf_reader import read_mesh, split_gltf
from services.assets.visuals import merge_meshes

FORMATS = ("glb", "gltf", "obj", "ply", "stl", "zip")
_HEAD = 1 << 20  # bytes looked at when sniffing text formats
_OBJ_LINE = re.compile(rb"(?m)^[ \t]*v[ \t]+[-+.\dnNiI]")


def sniff_format(data: bytes) -> str | None:
    """The format of ``data`` from its content alone: one of :data:`FORMATS`, or None when unrecognised."""
    if data[:4] == b"glTF":
        return "glb"
    if data[:4] == ZIP_MAGIC:
        return "zip"
    if data[:4] in (b"ply\n", b"ply\r"):
        return "ply"
    if len(data) >= 84 and 84 + 50 * struct.unpack_from("<I", data, 80)[0] == len(data):
        return "stl"  # binary STL: 80-byte header, triangle count, 50 bytes per triangle
    head = data[:_HEAD]
    if b"\x00" in head:
        return None
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text[:1] == b"{":
        return "gltf" if b'"asset"' in head else None
    if text[:5].lower() == b"solid" and b"facet" in head:
        return "stl"
    if _OBJ_LINE.search(head):
        return "obj"
    return None


def _normalise_type(file_type: str) -> str:
    t = file_type.lower().lstrip(".")
    if t not in FORMATS:
        raise AssetError("unsupported_format", f"file type {file_type!r} is not one of {', '.join(FORMATS)}")
    return t


def count_elements(data: bytes, fmt: str) -> tuple[int, int] | None:
    """Cheap lower bounds (vertices, faces) from headers or raw bytes, without parsing; None when unknown."""
    if fmt == "obj":
        lead = 1 if data[:2] in (b"v ", b"v\t") else 0
        face_lead = 1 if data[:2] in (b"f ", b"f\t") else 0
        return (data.count(b"\nv ") + data.count(b"\nv\t") + lead,
                data.count(b"\nf ") + data.count(b"\nf\t") + face_lead)
    if fmt == "ply":
        end = data.find(b"end_header")
        header = data[:end if end >= 0 else _HEAD].decode("ascii", "replace")
        counts = dict(re.findall(r"(?m)^element\s+(\w+)\s+(\d+)", header))
        return int(counts.get("vertex", 0)), int(counts.get("face", 0))
    if fmt == "stl":
        if data[:5].lower() == b"solid" and b"facet" in data[:_HEAD]:
            n = data.count(b"facet normal")
        elif len(data) >= 84:
            n = struct.unpack_from("<I", data, 80)[0]
        else:
            return None
        return 3 * n, n
    if fmt in ("glb", "gltf"):
        header, _ = split_gltf(data)
        accessors = header.get("accessors", [])
        vertices = faces = 0
        try:
            for mesh in header.get("meshes", []):
                counted = set()  # a mesh's primitives with one POSITION accessor (one per material) share vertices
                for prim in mesh.get("primitives", []):
                    position = prim["attributes"]["POSITION"]
                    if position not in counted:
                        vertices += int(accessors[position]["count"])
                        counted.add(position)
                    if prim.get("mode", 4) == 4 and "indices" in prim:
                        faces += int(accessors[prim["indices"]]["count"]) // 3
        except (KeyError, IndexError) as e:
            raise AssetError("glb_index_out_of_range",
                             f"{fmt} mesh primitives reference missing accessors ({e!r})") from None
        except (TypeError, ValueError, AttributeError) as e:
            raise AssetError("glb_corrupt", f"{fmt} meshes or accessors are malformed ({e!r})") from None
        return vertices, faces
    return None


def _check_limits(vertices: int, faces: int, max_vertices: int | None, max_faces: int | None, what: str) -> None:
    if max_vertices is not None and vertices > max_vertices:
        raise AssetError("mesh_too_large", f"{what} has {vertices} vertices, more than the limit of {max_vertices}")
    if max_faces is not None and faces > max_faces:
        raise AssetError("mesh_too_large", f"{what} has {faces} faces, more than the limit of {max_faces}")


def load_mesh(source: str | os.PathLike | bytes, file_type: str | None = None, *, max_vertices: int | None = None,
              max_faces: int | None = None, keep_vertex_order: bool = False) -> trimesh.Trimesh:
    """Load ``source`` (a path or the file's bytes) as one :class:`trimesh.Trimesh`: vertices (V, 3), faces (F, 3).

    The format comes from :func:`sniff_format`; ``file_type`` is only a fallback for content that cannot be
    sniffed, and a declared type that contradicts the content raises ``format_mismatch`` (GLB and glTF count
    as one family). GLB/glTF go through :func:`services.assets.gltf_reader.read_mesh` (Draco included), the others
    through trimesh. From a path, OBJ materials/textures and glTF external files are resolved next to the file.
    UVs and materials are kept; no vertex merging or other processing is done. OBJ vertices are split where a
    position has several UVs/normals; ``keep_vertex_order=True`` keeps exactly the OBJ ``v`` list and order
    (one UV per vertex, as RigNet rigs index it). ``max_vertices`` / ``max_faces`` bound the result.
    """
    path = None
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
    else:
        path = os.fspath(source)
        try:
            with open(path, "rb") as f:
                data = f.read()
        except OSError as e:
            raise AssetError("mesh_unreadable", f"cannot read {path!r}: {e.strerror}") from None
    what = os.path.basename(path) if path else "mesh"
    if not data:
        raise AssetError("mesh_empty", f"{what} is empty (0 bytes)")

    fmt = sniff_format(data)
    declared = _normalise_type(file_type) if file_type else None
    if fmt is None:
        if declared is None:
            raise AssetError("unsupported_format", f"{what} is not a GLB, glTF, OBJ, PLY, STL or ZIP file")
        fmt = declared
    elif declared is not None and declared != fmt and {declared, fmt} != {"glb", "gltf"}:
        raise AssetError("format_mismatch", f"{what} was declared {declared} but its content is {fmt}")

    if fmt == "zip":
        with unpacked_model(data) as model:
            mesh = load_mesh(model, max_vertices=max_vertices, max_faces=max_faces,
                             keep_vertex_order=keep_vertex_order)
        mesh.metadata["archive"] = True
        return mesh
    counts = count_elements(data, fmt)
    if counts is not None:
        _check_limits(*counts, max_vertices, max_faces, what)

    if fmt in ("glb", "gltf"):
        mesh = read_mesh(path or data)
    else:
        mesh = _load_with_trimesh(data, fmt, path, what, keep_vertex_order)
    if mesh is None or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise AssetError("mesh_empty", f"{what} contains no triangle mesh")
    vertices = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.faces)
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.isfinite(vertices).all(axis=1)))
        raise AssetError("mesh_non_finite", f"{what} has {bad} vertices with NaN or Inf coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise AssetError("mesh_bad_faces", f"{what} has faces indexing vertex {int(faces.max())} of {len(vertices)}")
    _check_limits(len(vertices), len(faces), max_vertices, max_faces, what)
    mesh.metadata["file_type"] = fmt
    return mesh


def _load_with_trimesh(data: bytes, fmt: str, path: str | None, what: str, keep_vertex_order: bool):
    """OBJ/PLY/STL through trimesh: the scene's triangle meshes merged (transforms applied; each keeps its material,
    see :func:`services.assets.visuals.merge_meshes`), or None."""
    resolver = trimesh.resolvers.FilePathResolver(path) if path else None
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, resolver=resolver, force="scene", process=False,
                              maintain_order=keep_vertex_order)
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        # one material per part, not trimesh's packed one; with maintain_order every part holds all the OBJ vertices
        shared = keep_vertex_order and len(meshes) > 1 and all(
            np.array_equal(m.vertices, meshes[0].vertices) for m in meshes[1:])
        mesh = merge_meshes(meshes, shared_vertices=shared) if meshes else None
    except Exception as e:  # trimesh raises anything from IndexError to struct.error on broken files
        raise AssetError("mesh_unreadable", f"{what} could not be read as {fmt}: {type(e).__name__}: {e}") from None
    return mesh
