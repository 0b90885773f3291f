"""GET /v1/jobs/{id}/viewer in real Debian Chromium (playwright-core): the API (uvicorn, real HTTP) serves the page,
three.js vendored under /static/vendor/three and the job's files; authorised by the signed token of links.viewer
(never the API key). The page loads the animated GLB, shows the bone count, shows the input video beside it, and
the 3D view differs between two timeline positions."""
from __future__ import annotations

import hashlib
import json
import socket
import subprocess
import threading
import time
import uuid
from datetime import datetime, timedelta, timezone
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn

from api.app import create_app
from services.assets.glb_writer import write_glb
from services.pipeline.backend import open_backend
from services.settings import Settings
from tests.browser.test_threejs_glb import CHROMIUM, HERE, _missing
from tests.helpers_gltf import fish

REPO = HERE.parents[1]
pytestmark = [pytest.mark.browser, pytest.mark.skipif(_missing() is not None, reason=str(_missing()))]


def _motion(num_joints: int):
    from services.rig.motion import Motion

    frames, fps = 11, 10.0
    rng = np.random.default_rng(3)
    axis = rng.normal(size=(frames, num_joints, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.linspace(0, 1.2, frames)[:, None, None]
    q = np.concatenate([axis * np.sin(angle / 2), np.broadcast_to(np.cos(angle / 2), (frames, num_joints, 1))], -1)
    return Motion(q, np.zeros((frames, 3)), fps, name="wiggle")


@pytest.fixture()
def api(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", database_url=None, redis_url=None, s3_endpoint_url=None)
    backend = open_backend(settings)
    app = create_app(settings, backend=backend, enqueue=lambda *a: None, broker_ping=lambda: None)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", backend
    server.should_exit = True
    thread.join(10)


def _animate_job(backend, folder: Path) -> tuple[str, int]:
    """A succeeded animate job, as the worker leaves it: the animated GLB as its output, the video as its input."""
    store, blobs = backend.store, backend.blobs
    mesh, rig = fish()
    write_glb(mesh, rig, folder / "animated.glb", _motion(rig.num_joints))
    video = (REPO / "examples" / "fish" / "input.mp4").read_bytes()
    later = datetime.now(timezone.utc) + timedelta(days=1)
    upload_id = "upl_" + uuid.uuid4().hex
    info = blobs.put_bytes(f"uploads/local/{upload_id}", video, "video/mp4")
    store.create_upload("local", id=upload_id, blob_key=f"uploads/local/{upload_id}", filename="input.mp4",
                        kind="video", format="mp4", media_type="video/mp4", bytes=info.bytes, sha256=info.sha256,
                        metadata={}, expires_at=later)
    job = store.create_job("local", "animate", {"rig": upload_id, "video": upload_id}, {}, expires_at=later)
    store.start_stage(job.id, "animate")
    glb = (folder / "animated.glb").read_bytes()
    key = f"jobs/{job.id}/animate/animated.glb"
    blobs.put_bytes(key, glb, "model/gltf-binary")
    store.add_output(job.id, {"name": "animated.glb", "kind": "animated_mesh", "media_type": "model/gltf-binary",
                              "blob_key": key, "bytes": len(glb), "sha256": hashlib.sha256(glb).hexdigest()})
    assert store.complete_stage(job.id, "animate", None)
    return job.id, rig.num_joints


def test_viewer_shows_bones_video_and_animation(api, tmp_path):
    base, backend = api
    job_id, joints = _animate_job(backend, tmp_path)
    body = httpx.get(f"{base}/v1/jobs/{job_id}").json()
    viewer = body["links"]["viewer"]
    assert viewer.startswith(f"{base}/v1/jobs/{job_id}/viewer?token=")
    # the token is the page's only credential: without it, or tampered, the page and its files are refused
    assert httpx.get(f"{base}/v1/jobs/{job_id}/viewer").status_code == 401
    assert httpx.get(viewer[:-3] + "AAA").status_code == 401
    assert httpx.get(f"{base}/v1/jobs/{job_id}/viewer/files/animated.glb").status_code == 401
    page = httpx.get(viewer)
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert "no-referrer" in page.headers["referrer-policy"] and "script-src 'self'" in page.headers["content-security-policy"]
    assert "cdn" not in page.text.lower() and "/static/vendor/three/three.module.js" in page.text
    assert httpx.get(f"{base}/static/vendor/three/LICENSE").text.startswith("The MIT License")

    shots = tmp_path / "shots"
    shots.mkdir()
    proc = subprocess.run(["node", str(HERE / "viewer_shots.mjs"), viewer, str(shots), "0,0.9", CHROMIUM],
                          capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert out["console"] == [], out["console"]
    assert "error" not in out["viewer"], out["viewer"]
    assert out["boneText"] == f"{joints} bones" and out["viewer"]["bones"] == joints
    assert out["viewer"]["duration"] == pytest.approx(1.0)
    assert out["video"]["shown"] and out["video"]["src"].startswith("viewer/files/input-video?token=") and "token=" in out["video"]["src"]
    assert [s["label"] for s in out["shots"]] == ["0.00 s", "0.90 s"]
    first, second = (Path(s["file"]).read_bytes() for s in out["shots"])
    assert len(first) > 1000 and first != second

    from PIL import Image

    a, b = (np.asarray(Image.open(s["file"]).convert("RGB"), dtype=np.int16) for s in out["shots"])
    changed = (np.abs(a - b).max(axis=-1) > 16).mean()
    assert changed > 0.002, f"only {changed:.4%} of the pixels changed between the two times"
    assert (a.std(axis=(0, 1)) > 2).any(), "the first frame is blank"
