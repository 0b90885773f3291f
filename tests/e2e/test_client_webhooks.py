"""The batch client and webhooks against the real service (``puppeteer3d serve``: API + stage workers + the
webhooks worker), embedded mode: a resumed ``puppeteer3d submit`` neither duplicates jobs nor re-uploads; typed
client errors; a receiver on 127.0.0.1 (allow-listed) that fails twice gets the signed event on the third try."""
from __future__ import annotations

import http.server
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from api.client import Client, NotFound, Unprocessable, UnsupportedMediaType, sha256_file
from services.webhooks.signing import verify
from tests.e2e.service import REPO, Service

FISH = REPO / "examples" / "fish" / "fish.glb"


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("svc")
    s = Service({"PUPPETEER3D_DATA_DIR": str(root / "data"), "P3D_WEBHOOK_ALLOW_HOSTS": "127.0.0.1",
                 "P3D_WEBHOOK_BACKOFF_SCALE": "0.01", "P3D_RATE_PER_S": "0"}, root)
    s.wait_ready()
    s.data_dir = root / "data"
    yield s
    s.stop()


def _meshes(folder: Path) -> list[Path]:
    """Three different meshes: the example GLB and the fixture fish at two scales as PLY."""
    from services.assets.mesh_io import load_mesh

    folder.mkdir()
    out = [folder / "fish.glb"]
    out[0].write_bytes(FISH.read_bytes())
    for scale in (1.0, 2.0):
        mesh = load_mesh(REPO / "tests" / "fixtures" / "fish" / "mesh.obj")
        mesh.apply_scale(scale)
        path = folder / f"fish_x{scale:g}.ply"
        mesh.export(path)
        out.append(path)
    return out


def _submit(service, files, out: Path, wait=True):
    argv = [sys.executable, "-m", "api.cli", "submit", *map(str, files), "--server", service.url, "--type", "rig",
            "--concurrency", "3", "--out", str(out), "--no-progress", "--timeout", "240"]
    if wait:
        return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=400)
    return subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _count(service, table: str) -> int:
    with sqlite3.connect(service.data_dir / "jobs.sqlite3") as db:
        return db.execute(f"SELECT count(*) FROM {table}").fetchone()[0]


def test_a_resumed_batch_neither_duplicates_jobs_nor_reuploads(service, tmp_path):
    files = _meshes(tmp_path / "in")
    out = tmp_path / "out"
    uploads0, jobs0 = _count(service, "uploads"), _count(service, "jobs")
    # 1. the first run is killed (SIGKILL: no clean-up) as soon as its three jobs exist
    proc = _submit(service, files, out, wait=False)
    state_file = out / ".puppeteer3d-submit.json"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            entries = json.loads(state_file.read_text())["files"].values()
            if len(entries) == 3 and all(e.get("job_id") for e in entries):
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    state = json.loads(state_file.read_text())
    entries = sorted(state["files"].values(), key=lambda e: e["path"])
    assert len(entries) == 3 and all(e.get("job_id") and e.get("upload_id") for e in entries)
    # 2. a crash one step earlier: the job was created but not recorded, and an upload stored but not recorded
    del entries[0]["job_id"]
    del entries[1]["upload_id"], entries[1]["job_id"]
    state_file.write_text(json.dumps(state))
    # 3. the re-run finishes everything; the server's idempotency answers the unrecorded steps
    done = _submit(service, files, out)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3 succeeded, 0 failed" in done.stdout
    assert _count(service, "jobs") - jobs0 == 3
    assert _count(service, "uploads") - uploads0 == 3
    final = json.loads(state_file.read_text())["files"].values()
    for e in final:
        assert e["status"] == "succeeded"
        assert {Path(p).name for p in e["downloaded"]} >= {"rigged.glb", "rig.txt", "skeleton.txt"}
        for path, digest in e["downloaded"].items():
            assert sha256_file(path) == digest
    # 4. a third run has nothing left to do
    again = _submit(service, files, out)
    assert again.returncode == 0 and "3 succeeded" in again.stdout
    assert _count(service, "jobs") - jobs0 == 3 and _count(service, "uploads") - uploads0 == 3


def test_submit_exits_non_zero_with_the_reasons(service, tmp_path):
    bad = tmp_path / "broken.glb"
    bad.write_bytes(b"glTF but not really" * 10)
    good = tmp_path / "fish.glb"
    good.write_bytes(FISH.read_bytes())
    r = _submit(service, [bad, good], tmp_path / "out")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "1 succeeded, 1 failed" in r.stdout
    reason = next(line for line in r.stderr.splitlines() if line.startswith("FAILED"))
    assert str(bad) in reason and ("unsupported_media_type" in reason or "mesh_invalid" in reason), reason


class _Recording(httpx.HTTPTransport):
    def __init__(self):
        super().__init__()
        self.seen: list[tuple[str, str | None, int]] = []

    def handle_request(self, request):
        response = super().handle_request(request)
        self.seen.append((request.url.path, request.headers.get("if-none-match"), response.status_code))
        return response


def test_the_client_polls_with_etags_and_raises_typed_errors(service, tmp_path):
    transport = _Recording()
    with Client(service.url, transport=transport) as c:
        with pytest.raises(NotFound) as e:
            c.get_job("no-such-job")
        assert e.value.code == "not_found" and e.value.status == 404
        junk = tmp_path / "junk.bin"
        junk.write_bytes(b"\x00" * 100)
        with pytest.raises((UnsupportedMediaType, Unprocessable)) as e:
            c.upload(junk)
        with pytest.raises(Unprocessable) as e:
            c.create_job("rig", {"mesh": "upl_missing"})
        assert e.value.code == "invalid_input"
        up = c.upload(FISH)
        assert up["sha256"] == sha256_file(FISH)
        job = c.create_job("rig", {"mesh": up["id"]}, {"skin": "geometric"}, idempotency_key="client-test-1")
        assert c.create_job("rig", {"mesh": up["id"]}, {"skin": "geometric"},
                            idempotency_key="client-test-1")["id"] == job["id"]
        seen = []
        done = c.wait(job["id"], timeout_s=240, on_update=lambda j: seen.append(j["status"]))
        assert done["status"] == "succeeded" and seen[-1] == "succeeded"
        polls = [(inm, code) for path, inm, code in transport.seen if path == f"/v1/jobs/{job['id']}"]
        assert polls[0][0] is None and all(inm for inm, _ in polls[1:])  # every poll after the first is conditional
        assert all(code == 304 for inm, code in polls[1:-1] if code != 200) and len(polls) == len(seen) + sum(
            code == 304 for _, code in polls)
        assert any(j["id"] == job["id"] for j in c.list_jobs(type="rig"))
        path = c.download(done, "rigged.glb", tmp_path / "fish.glb")
        assert sha256_file(path) == next(o["sha256"] for o in done["outputs"] if o["name"] == "rigged.glb")
        assert done["links"]["viewer"].startswith(f"{service.url}/v1/jobs/{job['id']}/viewer?token=")


class _Receiver(http.server.BaseHTTPRequestHandler):
    answers: list[int] = []
    received: list[tuple[dict, bytes]] = []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["content-length"]))
        type(self).received.append((dict(self.headers), body))
        code = type(self).answers.pop(0) if type(self).answers else 200
        self.send_response(code)
        self.send_header("content-length", "0")
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.fixture
def receiver():
    _Receiver.answers, _Receiver.received = [500, 503], []
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/hooks", _Receiver
    httpd.shutdown()
    httpd.server_close()


def _wait_for(predicate, timeout_s=60):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise TimeoutError


def test_webhooks_are_signed_retried_and_logged(service, receiver):
    url, recv = receiver
    c = service.client
    assert c.post("/v1/webhooks", json={"url": "http://10.0.0.7/hook"}).status_code == 422  # not allow-listed
    assert c.post("/v1/webhooks", json={"url": "http://169.254.169.254/"}).status_code == 422
    r = c.post("/v1/webhooks", json={"url": url, "events": ["job.succeeded", "job.cancelled"]})
    assert r.status_code == 201, r.text
    hook = r.json()
    secret = hook["secret"]
    assert secret.startswith("whsec_")
    listed = c.get("/v1/webhooks").json()["webhooks"]
    assert [w["id"] for w in listed if w["id"] == hook["id"]] and all("secret" not in w for w in listed)

    up = c.post("/v1/uploads", files={"file": ("fish.glb", FISH.read_bytes())}).json()
    job = c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up["id"]}, "options": {"skin": "geometric"}}).json()
    assert service.poll(job["id"], timeout_s=240)["status"] == "succeeded"
    # fails twice (500, 503), then 200: three attempts, 0 s, 5 s and 300 s apart on the spec's schedule (x 0.01)
    deliveries = _wait_for(lambda: [d for d in c.get(f"/v1/jobs/{job['id']}/deliveries").json()["deliveries"]
                                    if d["status"] != "pending"])
    d = deliveries[0]
    assert (d["event"], d["status"], d["attempts"]) == ("job.succeeded", "succeeded", 3), d
    assert [a["status_code"] for a in d["log"]] == [500, 503, 200]
    assert len(recv.received) == 3
    bodies = {body for _, body in recv.received}
    assert len(bodies) == 1  # the same message each time
    headers, body = recv.received[-1]
    assert headers["webhook-id"] == d["id"] == recv.received[0][0]["webhook-id"]
    verify(body, headers, secret)
    event = json.loads(body)
    assert event["type"] == "job.succeeded" and event["data"]["id"] == job["id"]
    assert {o["name"] for o in event["data"]["outputs"]} >= {"rigged.glb"}
    # each output says what made it, as the job's own view does (skin: geometric, as asked)
    glb = next(o for o in event["data"]["outputs"] if o["name"] == "rigged.glb")
    assert glb["method"] == "geometric" and "checkpoint" not in glb
    assert next(o for o in event["data"]["outputs"] if o["name"] == "skeleton.txt")["method"] in ("model", "geometric")

    # rotation: the old secret stays valid for the grace period, so the next event carries both signatures
    rotated = c.post(f"/v1/webhooks/{hook['id']}:rotate-secret").json()
    assert rotated["secret"] != secret and rotated["previous_secret_expires_at"]
    recv.received.clear()
    jobs = [c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up["id"]}}).json() for _ in range(2)]
    assert c.post(f"/v1/jobs/{jobs[-1]['id']}:cancel").status_code == 202
    assert service.poll(jobs[-1]["id"])["status"] == "cancelled"
    _wait_for(lambda: recv.received)
    headers, body = recv.received[0]
    assert json.loads(body)["type"] == "job.cancelled" and len(headers["webhook-signature"].split()) == 2
    verify(body, headers, secret)
    verify(body, headers, rotated["secret"])
    service.poll(jobs[0]["id"])  # not subscribed to job.failed, and succeeded is delivered: let it finish

    assert c.delete(f"/v1/webhooks/{hook['id']}").status_code == 204
    assert c.get(f"/v1/webhooks/{hook['id']}").status_code == 404
    assert c.get(f"/v1/jobs/{job['id']}/deliveries").json()["deliveries"][0]["status"] == "succeeded"
