"""End to end over HTTP with real worker processes, in the embedded default (no servers): upload the bundled
example, rig it, poll, download the GLB, and validate it with the Khronos glTF-Validator."""
import hashlib

import pytest

from services.assets.gltf_validator import validate_glb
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
    glb = service.client.get(outputs["rigged.glb"]["url"])
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    assert hashlib.sha256(glb.content).hexdigest() == outputs["rigged.glb"]["sha256"]
    report = validate_glb(glb.content)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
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
