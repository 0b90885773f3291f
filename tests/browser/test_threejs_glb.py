"""three.js (vendored from services/assets/node/node_modules, served locally) in headless Debian Chromium loads our
animated fish GLB: one SkinnedMesh with the rig's bones, one clip, the texture, and CPU-skinned vertices at clip keys
equal to services.rig.kinematics on the same rig and weights."""
from __future__ import annotations

import functools
import http.server
import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from services.assets.glb_writer import pack_influences, unpack_influences, write_glb
from services.rig.kinematics import pose_vertices
from services.rig.motion import Motion
from tests.helpers_gltf import fish

HERE = Path(__file__).resolve().parent
NODE_DIR = HERE.parents[1] / "services" / "assets" / "node"
THREE = NODE_DIR / "node_modules" / "three"
CHROMIUM = os.environ.get("PUPPETEER3D_CHROMIUM", "/usr/bin/chromium")


def _missing() -> str | None:
    if not Path(CHROMIUM).is_file():
        return f"{CHROMIUM} is missing (apt-get install chromium)"
    if shutil.which("node") is None:
        return "node is not on PATH"
    if not (THREE / "package.json").is_file() or not (NODE_DIR / "node_modules" / "playwright-core").is_dir():
        return f"three / playwright-core are missing: run `npm ci` in {NODE_DIR}"
    return None


pytestmark = [pytest.mark.browser, pytest.mark.skipif(_missing() is not None, reason=str(_missing()))]


class _Handler(http.server.SimpleHTTPRequestHandler):
    """/three/... from the vendored three package, /viewer.html from this folder, anything else from ``directory``."""

    def translate_path(self, path: str) -> str:
        path = path.split("?", 1)[0]
        if path.startswith("/three/"):
            return str(THREE / path[len("/three/"):])
        if path == "/viewer.html":
            return str(HERE / "viewer.html")
        return super().translate_path(path)

    def log_message(self, *args) -> None:
        pass


@pytest.fixture()
def server(tmp_path):
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Handler, directory=str(tmp_path)))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}", tmp_path
    httpd.shutdown()
    httpd.server_close()


def _motion(num_joints: int, frames: int = 9, fps: float = 10.0) -> Motion:
    rng = np.random.default_rng(5)
    axis = rng.normal(size=(frames, num_joints, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.linspace(0, 0.9, frames)[:, None, None]
    q = np.concatenate([axis * np.sin(angle / 2), np.broadcast_to(np.cos(angle / 2), (frames, num_joints, 1))], axis=-1)
    disp = np.linspace(0, 0.02, frames)[:, None] * np.array([1.0, 0.5, 0.0])
    return Motion(q, disp, fps, name="wiggle")


def test_threejs_plays_our_animated_glb(server):
    base, folder = server
    mesh, rig = fish()
    motion = _motion(rig.num_joints)
    write_glb(mesh, rig, folder / "fish.glb", motion)
    keys = [0, motion.num_frames // 2, motion.num_frames - 1]
    times = ",".join(f"{k / motion.fps:.6f}" for k in keys)
    proc = subprocess.run(
        ["node", str(HERE / "run_page.mjs"), f"{base}/viewer.html?glb=/fish.glb&times={times}", CHROMIUM],
        capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    result = out["result"]
    assert "error" not in result, result.get("error")
    assert out["console"] == []
    assert result["skinnedMeshes"] == 1
    assert result["bones"] == rig.names
    duration = pytest.approx((motion.num_frames - 1) / motion.fps)
    assert result["clips"] == [{"name": "wiggle", "duration": duration, "tracks": rig.num_joints + 1}]
    assert result["texture"] == [256, 256]

    weights = unpack_influences(*pack_influences(rig.weights), rig.num_joints)
    expected, _ = pose_vertices(
        torch.as_tensor(mesh.vertices, dtype=torch.float64),
        torch.as_tensor(weights, dtype=torch.float64),
        torch.as_tensor(rig.joints, dtype=torch.float64),
        rig.parents.tolist(),
        torch.as_tensor(motion.rotations[keys], dtype=torch.float64),
        torch.as_tensor(motion.root_translation[keys], dtype=torch.float64),
    )
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    for frame, ours in zip(result["frames"], expected.numpy()):
        theirs = np.asarray(frame["vertices"]).reshape(-1, 3)
        assert np.abs(theirs - ours).max() <= 1e-4 * extent
    bbox0, bbox_mid = (np.asarray(result["frames"][i]["bbox"]) for i in (0, 1))
    np.testing.assert_allclose(bbox0, [mesh.bounds[0], mesh.bounds[1]], atol=1e-6)
    assert np.abs(bbox_mid - bbox0).max() > 0.1 * extent
