"""Hard rasterisation with OpenCV by the painter's algorithm: face-index buffers, silhouettes and flat shading.

Not differentiable. Used for IoU measurement, for seeding the masks with the rendered first frame, and to make
synthetic clips without an OpenGL context. Faces are drawn far to near by their mean depth, with 4 bits of
sub-pixel precision.
"""
from __future__ import annotations

import cv2
import numpy as np

_SHIFT = 4


def face_ids(uv: np.ndarray, depth: np.ndarray, faces: np.ndarray, width: int, height: int) -> np.ndarray:
    """uv (V, 2) pixels, depth (V,), faces (F, 3) -> (height, width) int32 index of the visible face, -1 if none.

    Faces with any vertex behind the camera (depth <= 0) are skipped.
    """
    out = np.full((height, width), -1, dtype=np.int32)
    tri = np.round(uv[faces] * (1 << _SHIFT)).astype(np.int32)  # (F, 3, 2)
    zf = depth[faces]
    keep = np.nonzero((zf > 0).all(axis=1) & (np.abs(tri) < 2**28).all(axis=(1, 2)))[0]
    for f in keep[np.argsort(-zf[keep].mean(axis=1), kind="stable")]:
        cv2.fillConvexPoly(out, tri[f], int(f), cv2.LINE_8, _SHIFT)
    return out


def silhouette(uv: np.ndarray, faces: np.ndarray, width: int, height: int) -> np.ndarray:
    """uv (V, 2) pixels, faces (F, 3) -> (height, width) bool coverage (no depth order needed).

    A face inside the image whose corners fall in one pixel or in two side by side is set as those pixels, all at
    once: that is what ``cv2.fillConvexPoly`` draws for it (on 90k random such triangles not one pixel differed;
    tests/unit/test_raster.py checks the whole image against OpenCV face by face), and on dense meshes most faces
    are such (86 % of a 250k-face mesh at 256 px). The others are drawn one by one, at about 2 us a call.
    """
    out = np.zeros((height, width), dtype=np.uint8)
    fixed = np.round(uv * (1 << _SHIFT)).astype(np.int32)  # (V, 2) OpenCV's sub-pixel coordinates
    pixel = (fixed + (1 << (_SHIFT - 1))) >> _SHIFT
    inside = ((fixed >= 0) & (fixed <= (np.array([width, height]) - 1) << _SHIFT)).all(axis=1)  # OpenCV clips
    a, b, c = (pixel[faces[:, i]] for i in range(3))
    span = (np.maximum(np.maximum(a, b), c) - np.minimum(np.minimum(a, b), c)).sum(axis=1)
    small = inside[faces[:, 0]] & inside[faces[:, 1]] & inside[faces[:, 2]] & (span <= 1)
    px = np.concatenate([a[small], b[small], c[small]])
    out[px[:, 1], px[:, 0]] = 1
    for t in fixed[faces[~small]]:
        cv2.fillConvexPoly(out, t, 1, cv2.LINE_8, _SHIFT)
    return out.astype(bool)


def flat_shade(vertices_cam: np.ndarray, faces: np.ndarray, ids: np.ndarray, face_colors: np.ndarray,
               background=(255, 255, 255)) -> np.ndarray:
    """Flat Lambert shading from a head light.

    vertices_cam (V, 3) camera coordinates; faces (F, 3); ids (H, W) from :func:`face_ids`;
    face_colors (F, 3) uint8 albedo. Returns (H, W, 3) uint8.
    """
    tri = vertices_cam[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
    view = tri.mean(axis=1)
    view /= np.linalg.norm(view, axis=1, keepdims=True).clip(1e-12)
    shade = 0.35 + 0.65 * np.abs((n * view).sum(axis=1))  # two-sided
    colors = np.clip(face_colors.astype(np.float32) * shade[:, None], 0, 255).astype(np.uint8)
    img = np.empty(ids.shape + (3,), dtype=np.uint8)
    img[:] = np.asarray(background, dtype=np.uint8)
    hit = ids >= 0
    img[hit] = colors[ids[hit]]
    return img
