"""End to end over HTTP with real worker processes, in the embedded default (no servers): upload the bundled
example, rig it, poll, download the GLB, and validate it with the Khronos glTF-Validator."""
import hashlib

import pygltflib
import pytest

from services.assets.gltf_validator import validate_glb
from services.pipeline import methods
from services.settings import Settings
from tests.e2e.service import REPO, Service


@pytest.fixture
def service(tmp_path):
    s = Service({"PUPPETEER3D_DATA_DIR": str(tmp_path / "data")}, tmp_path)
    s.wait_ready()
    yield s
    s.stop()


def test_rig_the_bundled_example_through_the_service(service, tmp_path):
    mesh = REPO / "examples" / "fish" / "fish.glb"
    up = service.client.post("/v1/uploads", files={"file": ("fish.glb", mesh.read_bytes())})
    assert up.status_code == 201, up.text
    job = service.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up.json()["id"]}}).json()
    done = service.poll(job["id"])
    assert done["status"] == "succeeded", done["error"]
    assert done["progress"] == 100 and done["attempts"] == 1 and done["finished_at"]
    outputs = {o["name"]: o for o in done["outputs"]}
    assert {"rigged.glb", "rig.txt", "skeleton.txt"} <= set(outputs)
    # each rig output says which method 'auto' chose (by models/*/metrics.json) and which checkpoint it loaded
    for names, kind in ((["skeleton.txt"], "skeleton"), (["rig.txt", "rigged.glb"], "skin")):
        chosen = methods.choose(kind, "auto", Settings(models_dir=REPO / "models"))
        assert all((outputs[n]["method"], outputs[n]["checkpoint"]) == (chosen.method, chosen.checkpoint_name)
                   for n in names), (kind, [outputs[n] for n in names])
    assert outputs["rig.txt"]["checkpoint"] == "skin-v1"
    glb = service.client.get(outputs["rigged.glb"]["url"])
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    assert hashlib.sha256(glb.content).hexdigest() == outputs["rigged.glb"]["sha256"]
    report = validate_glb(glb.content)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    made_by = pygltflib.GLTF2.load_from_bytes(glb.content).asset.extras["puppeteer3d"]  # so does the GLB
    assert made_by == {k: {f: outputs[n][f] for f in ("method", "checkpoint") if outputs[n][f]}
                       for k, n in (("skeleton", "skeleton.txt"), ("skin", "rigged.glb"))}
    # the texture of the input survives into the rigged GLB
    assert report["info"]["resources"] and any(r.get("image") for r in report["info"]["resources"])


def test_cancel_a_queued_job(service):
    mesh = REPO / "examples" / "fish" / "fish.glb"
    up = service.client.post("/v1/uploads", files={"file": ("fish.glb", mesh.read_bytes())}).json()
    jobs = [service.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up["id"]}}).json()
            for _ in range(3)]
    r = service.client.post(f"/v1/jobs/{jobs[-1]['id']}:cancel")
    assert r.status_code == 202
    final = [service.poll(j["id"]) for j in jobs]
    assert [j["status"] for j in final] == ["succeeded", "succeeded", "cancelled"]
    assert final[-1]["outputs"] == []


def test_render_job_gives_the_eight_first_frame_images(service):
    from io import BytesIO

    from PIL import Image

    mesh = REPO / "examples" / "fish" / "fish.glb"
    up = service.client.post("/v1/uploads", files={"file": ("fish.glb", mesh.read_bytes())}).json()
    job = service.client.post("/v1/jobs", json={"type": "render", "inputs": {"mesh": up["id"]},
                                                "options": {"width": 128, "height": 96}}).json()
    done = service.poll(job["id"])
    assert done["status"] == "succeeded", done["error"]
    pngs = [o for o in done["outputs"] if o["media_type"] == "image/png"]
    assert len(pngs) == 8 and {o["name"] for o in pngs} >= {"render_front.png", "render_back_left.png"}
    image = Image.open(BytesIO(service.client.get(pngs[0]["url"]).content))
    assert image.size == (128, 96)
    assert len(image.convert("L").getcolors(256)) > 10  # the mesh is drawn, not a blank frame


def test_pipeline_rigs_then_animates_from_the_video(service):
    mesh, video = REPO / "examples" / "fish" / "fish.glb", REPO / "examples" / "fish" / "input.mp4"
    ids = {name: service.client.post("/v1/uploads", files={"file": (p.name, p.read_bytes())}).json()["id"]
           for name, p in (("mesh", mesh), ("video", video))}
    job = service.client.post("/v1/jobs", json={"type": "pipeline", "inputs": ids,
                                                "options": {"max_seconds": 2, "fps": 5}}).json()
    done = service.poll(job["id"], timeout_s=600)
    assert done["status"] == "succeeded", done["error"]
    outputs = {o["name"]: o for o in done["outputs"]}
    assert {"rigged.glb", "animated.glb", "preview.mp4", "report.json"} <= set(outputs)
    glb = service.client.get(outputs["animated.glb"]["url"]).content
    report = validate_glb(glb)
    assert report["issues"]["numErrors"] == 0
    assert report["info"]["animationCount"] == 1
    # the animated GLB still says what made its rig, as the rigged one does
    rigged = service.client.get(outputs["rigged.glb"]["url"]).content
    made_by = pygltflib.GLTF2.load_from_bytes(rigged).asset.extras["puppeteer3d"]
    assert pygltflib.GLTF2.load_from_bytes(glb).asset.extras["puppeteer3d"] == made_by
    fit = service.client.get(outputs["report.json"]["url"]).json()
    assert fit["frames"] == 10 and fit["iou_mean"] > 0.8


def test_animate_with_a_user_installed_depth_model(tmp_path):
    """A monocular depth model (ONNX) dropped into the models folder is offered by name and used by the animate
    worker: its output adds the depth term to the fit (the fixture's "disparity" is the frames' brightness)."""
    depth_dir = tmp_path / "models" / "depth"
    depth_dir.mkdir(parents=True)
    fixture = REPO / "tests" / "fixtures" / "depth" / "brightness.onnx"
    (depth_dir / "brightness.onnx").write_bytes(fixture.read_bytes())
    s = Service({"PUPPETEER3D_DATA_DIR": str(tmp_path / "data"), "PUPPETEER3D_MODELS_DIR": str(tmp_path / "models")},
                tmp_path)
    try:
        s.wait_ready()
        mesh, video = REPO / "examples" / "fish" / "fish.glb", REPO / "examples" / "fish" / "input.mp4"
        ids = {name: s.client.post("/v1/uploads", files={"file": (p.name, p.read_bytes())}).json()["id"]
               for name, p in (("mesh", mesh), ("video", video))}
        spec = {"type": "pipeline", "inputs": ids, "options": {"max_seconds": 1, "fps": 5, "depth_model": "nope"}}
        refused = s.client.post("/v1/jobs", json=spec)
        assert refused.status_code == 422 and refused.json()["code"] == "model_unavailable"
        assert "brightness" in refused.json()["detail"]  # lists what is installed
        spec["options"]["depth_model"] = "brightness"
        done = s.poll(s.client.post("/v1/jobs", json=spec).json()["id"], timeout_s=600)
        assert done["status"] == "succeeded", done["error"]
        outputs = {o["name"]: o for o in done["outputs"]}
        fit = s.client.get(outputs["report.json"]["url"]).json()
        assert fit["timings"]["depth"] > 0 and len(fit["loss_curves"]["depth"]) > 0
        assert validate_glb(s.client.get(outputs["animated.glb"]["url"]).content)["issues"]["numErrors"] == 0
        # a file that is not a depth model fails the job with a clear error, and the worker goes on
        (depth_dir / "junk.onnx").write_bytes(b"not a model")
        spec["options"]["depth_model"] = "junk"
        failed = s.poll(s.client.post("/v1/jobs", json=spec).json()["id"], timeout_s=600)
        assert failed["status"] == "failed" and failed["error"]["code"] == "model_unavailable"
        assert "junk.onnx: not a loadable ONNX model" in failed["error"]["message"]
        spec["options"]["depth_model"] = "brightness"
        assert s.poll(s.client.post("/v1/jobs", json=spec).json()["id"], timeout_s=600)["status"] == "succeeded"
    finally:
        s.stop()


def _worker_pid(service, queue: str) -> int | None:
    """The pid of ``serve``'s worker child for ``queue``, from /proc."""
    from pathlib import Path

    for task in Path(f"/proc/{service.proc.pid}/task").iterdir():
        for pid in (task / "children").read_text().split():
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            if b"worker" in cmd and queue.encode() in cmd:
                return int(pid)
    return None


def test_a_killed_worker_is_restarted_and_its_queue_served(service):
    import os
    import signal

    old = _worker_pid(service, "skeleton")
    assert old is not None
    os.killpg(old, signal.SIGKILL)  # as the OOM killer would: no warm shutdown
    mesh = REPO / "examples" / "fish" / "fish.glb"
    up = service.client.post("/v1/uploads", files={"file": ("fish.glb", mesh.read_bytes())}).json()
    job = service.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up["id"]}}).json()
    done = service.poll(job["id"], timeout_s=300)
    assert done["status"] == "succeeded", done["error"]
    new = _worker_pid(service, "skeleton")
    assert new is not None and new != old
    assert b"worker --queue skeleton exited with -9; restarting it" in open(service.log.name, "rb").read()


def test_the_readme_demo_runs_and_runs_again(tmp_path):
    """`make demo` (`puppeteer3d demo`): the bundled example through the service, twice into the same folder, as a
    user who runs the README's command again does."""
    import subprocess
    import sys

    out = tmp_path / "demo"
    for run in range(2):
        r = subprocess.run([sys.executable, "-m", "api.cli", "demo", "--out", str(out)], cwd=REPO, capture_output=True,
                           text=True, timeout=900)
        assert r.returncode == 0, f"run {run}: {r.stderr[-2000:]}"
        assert "animated.glb: 0 errors" in r.stdout
    assert validate_glb((out / "animated.glb").read_bytes())["info"]["animationCount"] == 1
