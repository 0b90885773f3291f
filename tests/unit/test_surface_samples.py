"""Surface samples and farthest-point subsets of services/geometry/surface_samples."""
from __future__ import annotations

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from services.geometry.surface_samples import face_points, farthest_point_indices, sample_faces, sample_faces_evenly


def test_farthest_point_sample_covers_the_cloud():
    rng = np.random.default_rng(3)
    pts = torch.as_tensor(rng.uniform(-1, 1, (2, 500, 3)), dtype=torch.float32)
    idx = farthest_point_indices(pts, 32)
    assert idx.shape == (2, 32) and all(len(set(row.tolist())) == 32 for row in idx)
    far = (pts - pts.mean(1, keepdim=True)).norm(dim=-1).argmax(1)
    assert torch.equal(idx[:, 0], far)
    # coverage: every point lies closer to the sample than a random sample of the same size gets
    cover = torch.cdist(pts, torch.gather(pts, 1, idx[..., None].expand(-1, -1, 3))).amin(-1).amax(-1)
    rand = torch.cdist(pts, pts[:, :32]).amin(-1).amax(-1)
    assert (cover < rand).all()


def test_every_prefix_of_the_fits_samples_covers_the_surface_evenly():
    # the optimiser's coarse stages use the first samples only: each prefix must leave no large gap
    sphere = trimesh.creation.icosphere(3)
    V, F = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    dense = trimesh.sample.sample_surface(sphere, 20000, seed=0)[0]
    face, bary = sample_faces_evenly(V, F, 1200, np.random.default_rng(0))
    assert face.shape == (1200,) and np.allclose(bary.sum(axis=1), 1) and (bary >= 0).all()
    again = sample_faces_evenly(V, F, 1200, np.random.default_rng(0))
    assert np.array_equal(face, again[0]) and np.array_equal(bary, again[1])
    iid_face, iid_bary = sample_faces(V, F, 1200, np.random.default_rng(0))

    def gap(f, b, n):  # the largest distance from the surface to the nearest of the first n samples
        return cKDTree(face_points(V, F, f[:n], b[:n])).query(dense)[0].max()

    for n in (100, 400, 1200):
        assert gap(face, bary, n) < 0.75 * gap(iid_face, iid_bary, n)


def test_face_points_blend_any_per_vertex_value():
    # positions and skin weights go through the same blend: corners give the corner, centroids the mean
    sphere = trimesh.creation.icosphere(1)
    V, F = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    W = np.random.default_rng(0).dirichlet(np.ones(5), len(V))  # (V, 5), rows sum to 1
    face = np.arange(len(F))
    np.testing.assert_allclose(face_points(V, F, face, np.eye(3)[np.full(len(F), 2)]), V[F[:, 2]])
    np.testing.assert_allclose(face_points(V, F, face, np.full((len(F), 3), 1 / 3)), V[F].mean(axis=1))
    w = face_points(W, F, *sample_faces(V, F, 300, np.random.default_rng(1)))
    assert w.shape == (300, 5) and np.allclose(w.sum(axis=1), 1)
