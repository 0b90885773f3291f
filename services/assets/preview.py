"""Offscreen pyrender images of a mesh from the preset cameras: the first frame a user gives a video generator, and a
rig preview with the bones drawn over the mesh.

Headless by EGL (Mesa's software driver where there is no GPU): this module sets ``PYOPENGL_PLATFORM=egl`` unless
it is already set, before pyrender loads OpenGL. Debian packages: libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri.
The mesh is first moved into the cameras' frame (:func:`services.assets.cameras.camera_frame`: bounding-box centre
at the origin, longest side 1); images are (H, W, 3) uint8 RGB on a white background.
"""
from __future__ import annotations

import io
import os
from typing import Iterable

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
if not hasattr(np, "infty"):
    np.infty = np.inf  # pyrender 0.1.45 still uses the alias numpy 2 removed
import pyrender  # noqa: E402
import trimesh  # noqa: E402
from trimesh.visual.material import MultiMaterial  # noqa: E402
from PIL import Image  # noqa: E402

from services.assets.cameras import PRESETS, Camera, camera_frame, preset  # noqa: E402
from services.rig.rig import Rig  # noqa: E402

WHITE = (1.0, 1.0, 1.0, 1.0)
BONE_RGB = (0.55, 0.10, 0.85)
JOINT_RGB = (0.95, 0.55, 0.10)
ROOT_RGB = (0.85, 0.10, 0.10)


def _cameras(cameras: Iterable[str | Camera] | None) -> list[Camera]:
    if cameras is None:
        return list(PRESETS.values())
    return [c if isinstance(c, Camera) else preset(c) for c in cameras]


def _normalised(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    out = mesh.copy()
    out.vertices = camera_frame(mesh.vertices).apply(mesh.vertices)
    return out


def pyrender_mesh(mesh: trimesh.Trimesh, smooth: bool = True) -> pyrender.Mesh:
    """``pyrender.Mesh.from_trimesh``, but a ``MultiMaterial`` mesh (which pyrender does not understand) becomes one
    primitive per material, each over all the vertices (normals of the whole mesh, so seams stay smooth)."""
    visual = mesh.visual
    material = getattr(visual, "material", None)
    if not isinstance(material, MultiMaterial) or visual.face_materials is None:
        return pyrender.Mesh.from_trimesh(mesh, smooth=smooth)
    fm = np.asarray(visual.face_materials, dtype=np.int64)
    normals = mesh.vertex_normals if smooth else None
    parts = [trimesh.Trimesh(mesh.vertices, mesh.faces[fm == i], vertex_normals=normals, process=False,
                             visual=trimesh.visual.TextureVisuals(uv=visual.uv, material=material.materials[i]))
             for i in np.unique(fm)]
    return pyrender.Mesh.from_trimesh(parts, smooth=smooth)


def _pyrender_camera(camera: Camera, width: int, height: int) -> pyrender.IntrinsicsCamera:
    K = camera.intrinsics(width, height)
    return pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], znear=camera.znear, zfar=camera.zfar)


def _render(renderer: pyrender.OffscreenRenderer, meshes: list[pyrender.Mesh], camera: Camera,
            width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (colour (H, W, 3) uint8, depth (H, W) float32, 0 where nothing was hit). Lit by ambient light and a
    headlight at the camera, like Puppeteer's first-frame renders."""
    scene = pyrender.Scene(bg_color=WHITE, ambient_light=(0.45, 0.45, 0.45))
    for m in meshes:
        scene.add(m)
    pose = camera.pose()
    scene.add(_pyrender_camera(camera, width, height), pose=pose)
    scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.5), pose=pose)
    color, depth = renderer.render(scene)
    return np.ascontiguousarray(color[..., :3]), depth


def render_first_frames(
    mesh: trimesh.Trimesh, size: tuple[int, int] = (512, 512), cameras: Iterable[str | Camera] | None = None
) -> dict[str, np.ndarray]:
    """Textured renders of the (normalised) mesh: {camera name: (H, W, 3) uint8}; ``size`` is (W, H);
    ``cameras`` are preset names or Camera objects (default: all eight presets)."""
    width, height = size
    meshes = [pyrender_mesh(_normalised(mesh), smooth=True)]
    renderer = pyrender.OffscreenRenderer(width, height)
    try:
        return {c.name: _render(renderer, meshes, c, width, height)[0] for c in _cameras(cameras)}
    finally:
        renderer.delete()


def _skeleton_meshes(joints: np.ndarray, rig: Rig) -> list[pyrender.Mesh]:
    """Bones as cylinders and joints as spheres (root in red), sized for a mesh of longest side 1."""
    bones = [
        trimesh.creation.cylinder(radius=0.008, segment=joints[[p, c]], sections=12)
        for p, c in rig.bones()
        if np.linalg.norm(joints[c] - joints[p]) > 1e-9
    ]
    balls = [trimesh.creation.icosphere(subdivisions=1, radius=0.014).apply_translation(j) for j in joints[1:]]
    root = trimesh.creation.icosphere(subdivisions=1, radius=0.02).apply_translation(joints[0])
    parts = [(bones, BONE_RGB), (balls, JOINT_RGB), ([root], ROOT_RGB)]
    out = []
    for geoms, rgb in parts:
        if geoms:
            material = pyrender.MetallicRoughnessMaterial(baseColorFactor=(*rgb, 1.0), metallicFactor=0.0)
            out.append(pyrender.Mesh.from_trimesh(trimesh.util.concatenate(geoms), material=material, smooth=False))
    return out


def render_rig_preview(
    mesh: trimesh.Trimesh,
    rig: Rig,
    size: tuple[int, int] = (512, 512),
    cameras: Iterable[str | Camera] | None = ("front",),
    occluded_alpha: float = 0.75,
) -> dict[str, np.ndarray]:
    """The mesh with its skeleton drawn on top (x-ray: bones hidden by the mesh are blended in at
    ``occluded_alpha``); ``rig.joints`` are in the mesh's frame. Returns {camera name: (H, W, 3) uint8}."""
    width, height = size
    joints = camera_frame(mesh.vertices).apply(rig.joints)
    surface = [pyrender_mesh(_normalised(mesh), smooth=True)]
    skeleton = _skeleton_meshes(joints, rig)
    renderer = pyrender.OffscreenRenderer(width, height)
    out = {}
    try:
        for c in _cameras(cameras):
            color, depth = _render(renderer, surface, c, width, height)
            bone_color, bone_depth = _render(renderer, skeleton, c, width, height)
            drawn = bone_depth > 0
            hidden = drawn & (depth > 0) & (bone_depth > depth)
            img = color.astype(np.float32)
            img[drawn & ~hidden] = bone_color[drawn & ~hidden]
            img[hidden] = (1 - occluded_alpha) * img[hidden] + occluded_alpha * bone_color[hidden]
            out[c.name] = img.round().astype(np.uint8)
    finally:
        renderer.delete()
    return out


def to_png(image: np.ndarray) -> bytes:
    """(H, W, 3|4) uint8 -> PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()
