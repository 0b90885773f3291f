"""`serve --api-processes 2`: several HTTP server processes share one job store, every one of them answers for
every job, and stopping `serve` stops them all."""
import os

import httpx

from api.process_groups import group_members
from tests.e2e.service import Service

CUBE_OBJ = (b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n"
            b"f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n")


def test_two_api_processes_serve_the_same_jobs(tmp_path):
    s = Service({"PUPPETEER3D_DATA_DIR": str(tmp_path / "data")}, tmp_path, workers=False, api_processes=2)
    try:
        s.wait_ready()
        up = s.client.post("/v1/uploads", files={"file": ("cube.obj", CUBE_OBJ)})
        assert up.status_code == 201, up.text
        ids = []
        for _ in range(6):  # new connections: the kernel spreads them over both processes
            with httpx.Client(base_url=s.url, timeout=60) as c:
                r = c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up.json()["id"]}})
                assert r.status_code == 202, r.text
                ids.append(r.json()["id"])
        for job_id in ids:
            with httpx.Client(base_url=s.url, timeout=60) as c:
                assert c.get(f"/v1/jobs/{job_id}").json()["status"] == "queued"
        listed = s.client.get("/v1/jobs", params={"ids": ",".join(ids)}).json()["jobs"]
        assert sorted(j["id"] for j in listed) == sorted(ids)
        assert len(group_members(s.proc.pid)) >= 3  # serve's supervisor + 2 server processes
    finally:
        s.stop()
    assert group_members(s.proc.pid) == [] and os.path.exists(tmp_path / "data")
