"""What a mesh or rigged file contains and what is wrong with it: the data behind ``puppeteer3d inspect FILE``."""
from __future__ import annotations

import os

import numpy as np
import trimesh

from services.assets.errors import AssetError
from services.assets.gltf_reader import motion_drift, read_skinned, split_gltf
from services.assets.mesh_io import load_mesh, sniff_format
from services.rig.prune import prune_helper_joints

_DRIFT_TOLERANCE = 1e-4  # of the bbox diagonal


def _visual_counts(mesh: trimesh.Trimesh) -> tuple[int, int]:
    """(materials, textures) of a loaded mesh's visuals."""
    material = getattr(mesh.visual, "material", None)
    if material is None:
        return 0, 0
    materials = getattr(material, "materials", None) or [material]
    textures = sum(1 for m in materials if getattr(m, "image", None) is not None
                   or getattr(m, "baseColorTexture", None) is not None)
    return len(materials), textures


def inspect_file(path: str | os.PathLike) -> dict:
    """A JSON-ready summary of ``path``: format, bytes, vertices, faces, materials, textures, joints, clips
    (name, frames, duration), ``problems`` (strings; a file that cannot be read has its AssetError code and
    message there) and ``notes`` (reading policies that fired for a skinned glTF)."""
    path = os.fspath(path)
    info: dict = {"path": path, "format": None, "bytes": 0, "vertices": 0, "faces": 0, "materials": 0,
                  "textures": 0, "joints": 0, "clips": [], "problems": [], "notes": []}
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        info["problems"].append(f"mesh_unreadable: cannot read the file ({e.strerror})")
        return info
    info["bytes"] = len(data)
    info["format"] = sniff_format(data) if data else None
    try:
        mesh = load_mesh(path)
        info["vertices"], info["faces"] = len(mesh.vertices), len(mesh.faces)
        info["materials"], info["textures"] = _visual_counts(mesh)
        _mesh_problems(mesh, info["problems"])
        if info["format"] in ("glb", "gltf"):
            header, _ = split_gltf(data)
            info["materials"] = len(header.get("materials", []))
            info["textures"] = len(header.get("textures", []))
            if header.get("skins"):
                _skin_report(path, info)
    except AssetError as e:
        info["problems"].append(f"{e.code}: {e.message}")
    return info


def _mesh_problems(mesh: trimesh.Trimesh, problems: list[str]) -> None:
    area = mesh.area_faces
    degenerate = int(np.count_nonzero(area <= 1e-12 * max(float(area.max()), 1e-30)))
    if degenerate:
        problems.append(f"{degenerate} faces have zero area")
    unused = len(mesh.vertices) - len(np.unique(mesh.faces))
    if unused:
        problems.append(f"{unused} vertices are used by no face")


def _skin_report(path: str, info: dict) -> None:
    asset = read_skinned(path)
    rig = asset.rig
    info["joints"] = rig.num_joints
    info["notes"] = list(asset.notes)
    info["clips"] = [{"name": c.name, "frames": c.num_frames, "duration": round(c.duration, 6)} for c in asset.clips]
    if asset.skipped_meshes:
        info["problems"].append(f"static meshes outside the skeleton are not part of the rig: {asset.skipped_meshes}")
    pruned, kept = prune_helper_joints(rig)
    dropped = sorted(set(rig.names) - set(pruned.names))
    if dropped:
        info["problems"].append(f"{len(dropped)} joints weigh nothing and would be pruned as helpers: {dropped}")
    diag = float(np.linalg.norm(np.ptp(asset.mesh.vertices, axis=0))) or 1.0
    for clip in asset.clips:
        drift = motion_drift(clip.skinning[:, kept], pruned) / diag
        worst = np.argsort(-drift)[:3]
        if drift[worst[0]] > _DRIFT_TOLERANCE:
            names = [pruned.names[j] for j in worst if drift[j] > _DRIFT_TOLERANCE]
            info["problems"].append(
                f"clip {clip.name!r} translates or scales non-root joints ({', '.join(names)}): as a Motion (rotations"
                f" + root translation) joints drift up to {drift[worst[0]]:.2%} of the bbox diagonal")
