"""services.animation.raster: the silhouette's shortcut for small faces draws what OpenCV draws."""
from __future__ import annotations

import cv2
import numpy as np
import trimesh

from services.animation import raster


def _opencv(uv: np.ndarray, faces: np.ndarray, width: int, height: int) -> np.ndarray:
    """The reference: every face through cv2.fillConvexPoly, 4 bits of sub-pixel precision."""
    out = np.zeros((height, width), dtype=np.uint8)
    for t in np.round(uv[faces] * 16).astype(np.int32):
        cv2.fillConvexPoly(out, t, 1, cv2.LINE_8, 4)
    return out.astype(bool)


def test_silhouette_of_small_and_large_faces_matches_opencv_face_by_face():
    rng = np.random.default_rng(0)
    width, height = 40, 30
    # a soup of triangles from sub-pixel to several pixels, a fifth degenerate, many on or past the image border
    # (OpenCV clips sub-pixel coordinates below 0 differently from rounding them)
    centres = rng.uniform(-3, [width + 3, height + 3], (30_000, 1, 2))
    sizes = rng.choice([0.3, 1.0, 2.0, 6.0], (30_000, 1, 1), p=[0.4, 0.3, 0.2, 0.1])
    uv = (centres + rng.uniform(-0.5, 0.5, (30_000, 3, 2)) * sizes).reshape(-1, 2)
    faces = np.arange(len(uv)).reshape(-1, 3)
    degenerate = rng.uniform(size=len(faces)) < 0.2
    faces[degenerate, 2] = faces[degenerate, 1]
    for k in range(0, len(faces), 300):  # a few faces at a time, so that the images do not fill up
        np.testing.assert_array_equal(raster.silhouette(uv, faces[k:k + 300], width, height),
                                      _opencv(uv, faces[k:k + 300], width, height))


def test_silhouette_of_a_dense_mesh_matches_opencv_face_by_face():
    m = trimesh.creation.icosphere(5)  # 20k faces, most of them under a pixel at 64 px
    for side, shift in ((64, 0.0), (200, 0.3), (48, -0.45)):
        uv = m.vertices[:, :2] * side * 0.6 + side * (0.5 + shift)
        np.testing.assert_array_equal(raster.silhouette(uv, m.faces, side, side), _opencv(uv, m.faces, side, side))
