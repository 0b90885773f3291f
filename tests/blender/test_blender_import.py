"""Blender's glTF importer (bpy 5.0.1 in .venv-blender) reads our animated fish GLB: one armature with the rig's
bones and hierarchy, vertex groups carrying the written weights, an action spanning the clip, and deformed vertices
at clip keys equal to services.rig.kinematics on the same rig and weights."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from services.assets.glb_writer import pack_influences, unpack_influences, write_glb
from services.rig.kinematics import pose_vertices
from services.rig.motion import Motion
from tests.helpers_gltf import fish

HERE = Path(__file__).resolve().parent
BLENDER_PYTHON = HERE.parents[1] / ".venv-blender" / "bin" / "python"

pytestmark = [
    pytest.mark.blender,
    pytest.mark.skipif(
        not BLENDER_PYTHON.is_file(),
        reason=f"{BLENDER_PYTHON} is absent: create it with `make blender` (bpy==5.0.1, numpy<2, Python 3.11)",
    ),
]


def _motion(num_joints: int, frames: int = 9, fps: float = 10.0) -> Motion:
    rng = np.random.default_rng(11)
    axis = rng.normal(size=(frames, num_joints, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.linspace(0, 0.9, frames)[:, None, None]
    q = np.concatenate([axis * np.sin(angle / 2), np.broadcast_to(np.cos(angle / 2), (frames, num_joints, 1))], -1)
    disp = np.linspace(0, 0.02, frames)[:, None] * np.array([0.0, 1.0, 0.5])
    return Motion(q, disp, fps, name="wiggle")


def test_blender_imports_our_animated_glb(tmp_path):
    mesh, rig = fish()
    motion = _motion(rig.num_joints)
    write_glb(mesh, rig, tmp_path / "fish.glb", motion)
    keys = [0, motion.num_frames // 2, motion.num_frames - 1]
    out = tmp_path / "blender.json"
    proc = subprocess.run(
        [str(BLENDER_PYTHON), str(HERE / "inspect_glb.py"), str(tmp_path / "fish.glb"), str(int(motion.fps)), str(out),
         *map(str, keys)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    got = json.loads(out.read_text())

    assert got["armatures"] == 1 and got["skinned_meshes"] == 1
    assert sorted(got["bones"]) == sorted(rig.names)
    parent_of = dict(zip(got["bones"], got["bone_parents"]))
    assert [parent_of[n] for n in rig.names] == [None] + [rig.names[p] for p in rig.parents[1:]]
    assert got["vertices"] == len(mesh.vertices)
    assert sorted(got["vertex_groups"]) == sorted(rig.names)
    written = unpack_influences(*pack_influences(rig.weights), rig.num_joints)
    column = [got["vertex_groups"].index(n) for n in rig.names]
    np.testing.assert_allclose(np.asarray(got["weights"])[:, column], written, atol=1e-6)
    assert got["actions"] == [["wiggle", 0.0, float(motion.num_frames - 1)]]

    expected, _ = pose_vertices(
        torch.as_tensor(mesh.vertices, dtype=torch.float64),
        torch.as_tensor(written, dtype=torch.float64),
        torch.as_tensor(rig.joints, dtype=torch.float64),
        rig.parents.tolist(),
        torch.as_tensor(motion.rotations[keys], dtype=torch.float64),
        torch.as_tensor(motion.root_translation[keys], dtype=torch.float64),
    )
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    for key, ours in zip(keys, expected.numpy()):
        theirs = np.asarray(got["posed"][str(key)])
        assert np.abs(theirs - ours).max() <= 1e-5 * extent
    assert np.abs(expected.numpy()[-1] - mesh.vertices).max() > 0.1 * extent
