"""Merge several triangle meshes into one without losing their materials.

``trimesh.util.concatenate`` packs the materials of the parts into one (an atlas texture, base-colour factors baked
or dropped), so a multi-material model comes out with the wrong colours. :func:`merge_meshes` keeps one material per
part instead: the result's visual is ``TextureVisuals(uv, MultiMaterial([...]), face_materials)``, which
:mod:`services.assets.glb_writer` writes as one primitive per material and
:func:`services.assets.preview.pyrender_mesh` renders the same way.
"""
from __future__ import annotations

import numpy as np
import trimesh
from trimesh.visual.material import MultiMaterial, PBRMaterial


def default_material(rgba=(255, 255, 255, 255), name: str = "default") -> PBRMaterial:
    """A plain PBR material: base colour ``rgba`` (uint8), not metallic, fully rough (the writer's default)."""
    return PBRMaterial(name=name, baseColorFactor=np.asarray(rgba, dtype=np.uint8), metallicFactor=0.0,
                       roughnessFactor=1.0)


def _materials_of(mesh: trimesh.Trimesh) -> tuple[list | None, np.ndarray | None]:
    """(materials, per-face index into them) of a textured mesh, or (None, None) for a colour-only or plain one."""
    visual = mesh.visual
    if not isinstance(visual, trimesh.visual.TextureVisuals) or visual.material is None:
        return None, None
    if isinstance(visual.material, MultiMaterial):
        fm = np.zeros(len(mesh.faces), np.int64) if visual.face_materials is None else visual.face_materials
        return list(visual.material.materials), np.asarray(fm, dtype=np.int64).reshape(len(mesh.faces))
    return [visual.material], np.zeros(len(mesh.faces), np.int64)


def merge_meshes(meshes: list[trimesh.Trimesh], shared_vertices: bool = False) -> trimesh.Trimesh:
    """One Trimesh of ``meshes``: vertices stacked in list order (counts unchanged), faces offset, vertex normals
    kept when any part has them, metadata merged.

    Visuals: without any textured part (all colour-only or plain) this is ``trimesh.util.concatenate`` (vertex
    colours stacked). When every part has the same one material it stays a plain ``TextureVisuals``. Otherwise the
    visual is a ``MultiMaterial`` of the distinct materials (by identity, first-seen order) with ``face_materials``;
    UVs are zero-filled for parts without them (None when no part has UVs); a part with neither material nor colours
    gets one shared plain white material, and a colour-only part gets a plain material of its mean vertex colour
    (exact for the usual single-colour part, per-vertex variation within it is lost).

    ``shared_vertices=True`` says every mesh holds the same vertex list (trimesh's OBJ loader with
    ``maintain_order`` gives one such mesh per material): the result has that list once and all the faces; UVs and
    normals come from the first mesh that has them.
    """
    if not meshes:
        raise ValueError("no meshes to merge")
    if len(meshes) == 1:
        return meshes[0]
    found = [_materials_of(m) for m in meshes]
    if shared_vertices and any(not np.array_equal(m.vertices, meshes[0].vertices) for m in meshes[1:]):
        raise ValueError("shared_vertices needs meshes with the same vertices")
    if all(materials is None for materials, _ in found):
        if not shared_vertices:
            return trimesh.util.concatenate(meshes)
        return trimesh.Trimesh(meshes[0].vertices, np.concatenate([m.faces for m in meshes]),
                               visual=meshes[0].visual.copy(), metadata=dict(meshes[0].metadata), process=False)

    distinct: list = []
    slot: dict[int, int] = {}
    plain = None

    def index_of(material) -> int:
        if id(material) not in slot:
            slot[id(material)] = len(distinct)
            distinct.append(material)
        return slot[id(material)]

    face_materials, uvs = [], []
    any_uv = any(getattr(m.visual, "uv", None) is not None for m in meshes)
    for mesh, (materials, fm) in zip(meshes, found):
        n = len(mesh.vertices)
        if materials is None:
            if mesh.visual.kind in ("vertex", "face"):
                rgba = np.asarray(mesh.visual.vertex_colors, dtype=np.float64).mean(axis=0).round()
                materials = [default_material(rgba, name=f"vertex_colour_{len(distinct)}")]
            else:
                if plain is None:
                    plain = default_material()
                materials = [plain]
            fm = np.zeros(len(mesh.faces), np.int64)
        lookup = np.array([index_of(m) for m in materials], dtype=np.int64)
        face_materials.append(lookup[fm])
        uv = getattr(mesh.visual, "uv", None)
        uvs.append(np.zeros((n, 2)) if uv is None else np.asarray(uv, dtype=np.float64).reshape(n, 2))

    uv = np.concatenate(uvs) if any_uv else None
    if shared_vertices:
        first = [m.visual.uv for m in meshes if getattr(m.visual, "uv", None) is not None]
        uv = np.asarray(first[0], dtype=np.float64) if first else None
    if len(distinct) == 1:
        visual = trimesh.visual.TextureVisuals(uv=uv, material=distinct[0])
    else:
        visual = trimesh.visual.TextureVisuals(uv=uv, material=MultiMaterial(distinct),
                                               face_materials=np.concatenate(face_materials))
    together = meshes[:1] if shared_vertices else meshes
    offsets = [0] * len(meshes) if shared_vertices else np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    vertices = np.concatenate([np.asarray(m.vertices, dtype=np.float64) for m in together])
    faces = np.concatenate([np.asarray(m.faces, dtype=np.int64).reshape(-1, 3) + o for m, o in zip(meshes, offsets)])
    normals = None
    with_normals = [m for m in meshes if "vertex_normals" in m._cache]
    if shared_vertices and with_normals:
        normals = np.asarray(with_normals[0].vertex_normals, dtype=np.float64)
    elif with_normals:
        normals = np.concatenate([np.asarray(m.vertex_normals, dtype=np.float64) for m in meshes])
    metadata: dict = {}
    for m in meshes:
        metadata.update(m.metadata)
    return trimesh.Trimesh(vertices, faces, vertex_normals=normals, visual=visual, metadata=metadata, process=False)
