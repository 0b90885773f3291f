"""``puppeteer3d submit PATH... --server URL --type rig|pipeline --out DIR``: a folder of meshes in, GLBs out.

Resumable: ``DIR/.puppeteer3d-submit.json`` records, per input, its upload id, job id, status and downloaded
outputs, written (atomically) after every step. Upload and job Idempotency-Keys are derived from the file's
sha256, the job type, the options and the video, so a re-run after a crash re-uploads nothing that finished, and
even a step that ran but was not yet recorded is answered by the server's stored response instead of repeated.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

STATE_FILE = ".puppeteer3d-submit.json"
MESH_SUFFIXES = {".glb", ".gltf", ".obj", ".ply", ".stl"}


def add_parser(sub) -> None:
    s = sub.add_parser("submit", help="upload meshes to a server, run rig/pipeline jobs, download the outputs")
    s.add_argument("paths", nargs="+", metavar="PATH", help="mesh files or folders of meshes")
    s.add_argument("--server", default=os.environ.get("P3D_SERVER", "http://127.0.0.1:8000"))
    s.add_argument("--api-key", default=os.environ.get("P3D_API_KEY"), help="or P3D_API_KEY")
    s.add_argument("--type", default="rig", choices=["rig", "pipeline"])
    s.add_argument("--video", help="reference video (needed for --type pipeline)")
    s.add_argument("--options", default="{}", help='job options as JSON, e.g. \'{"skin": "geometric"}\'')
    s.add_argument("--concurrency", type=int, default=4)
    s.add_argument("--timeout", type=float, default=3600, help="seconds to wait for each job")
    s.add_argument("--out", required=True, help="output folder (also holds the resumable state file)")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(fn=run)


def expand(paths: list[str]) -> list[Path]:
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in MESH_SUFFIXES)
        elif p.is_file():
            files.append(p)
        else:
            raise SystemExit(f"submit: {p} does not exist")
    return files


def job_key(mesh_sha: str, job_type: str, options: dict, video_sha: str | None) -> str:
    spec = json.dumps({"mesh": mesh_sha, "type": job_type, "options": options, "video": video_sha}, sort_keys=True)
    return "p3d-submit-" + hashlib.sha256(spec.encode()).hexdigest()[:48]


class State:
    """The resumable state: ``{"files": {job_key: {...}}, "video": {...}}``, saved after every change."""

    def __init__(self, path: Path) -> None:
        self.path, self.lock = path, threading.Lock()
        self.data = json.loads(path.read_text()) if path.exists() else {"version": 1, "files": {}}

    def entry(self, key: str) -> dict:
        return self.data["files"].setdefault(key, {})

    def update(self, entry: dict, **changes) -> None:
        with self.lock:
            entry.update(changes)
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.data, indent=1, sort_keys=True))
            os.replace(tmp, self.path)


def _process(client, state: State, key: str, entry: dict, args, options: dict, video_id: str | None) -> dict:
    from api.client import ApiError, ClientError, sha256_file

    try:
        if entry.get("status") == "succeeded" and entry.get("downloaded") and all(
                Path(p).exists() and sha256_file(p) == s for p, s in entry["downloaded"].items()):
            return entry  # finished in an earlier run
        if not entry.get("upload_id"):
            up = client.upload(entry["path"], idempotency_key=f"p3d-upload-{entry['sha256']}", sha256=entry["sha256"])
            state.update(entry, upload_id=up["id"])
        if not entry.get("job_id"):
            inputs = {"mesh": entry["upload_id"]}
            if video_id:
                inputs["video"] = video_id
            job = client.create_job(args.type, inputs, options, idempotency_key=key)
            state.update(entry, job_id=job["id"], status=job["status"])
        job = client.wait(entry["job_id"], timeout_s=args.timeout)
        error = job.get("error") or None
        state.update(entry, status=job["status"], error=error)
        if job["status"] == "succeeded":
            out_dir = Path(args.out) / entry["out_name"]
            downloaded = {}
            for o in job["outputs"]:
                dest = out_dir / o["name"]
                if not (dest.exists() and sha256_file(dest) == o["sha256"]):
                    client.download(job, o["name"], dest)
                downloaded[str(dest)] = o["sha256"]
            state.update(entry, downloaded=downloaded)
    except ApiError as exc:
        state.update(entry, status="failed", error={"code": exc.code, "message": exc.detail or exc.title})
    except (ClientError, OSError) as exc:
        state.update(entry, status="failed", error={"code": type(exc).__name__, "message": str(exc)})
    return entry


def run(args) -> int:
    from tqdm import tqdm

    from api.client import ApiError, Client, sha256_file

    try:
        options = json.loads(args.options)
        assert isinstance(options, dict)
    except (ValueError, AssertionError):
        print("submit: --options must be a JSON object", file=sys.stderr)
        return 2
    if args.type == "pipeline" and not args.video:
        print("submit: --type pipeline needs --video", file=sys.stderr)
        return 2
    files = expand(args.paths)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state = State(out / STATE_FILE)
    with Client(args.server, args.api_key) as client:
        video_id, video_sha = None, None
        if args.video:
            video_sha = sha256_file(args.video)
            v = state.data.setdefault("video", {})
            if v.get("sha256") != video_sha or not v.get("upload_id"):
                try:
                    up = client.upload(args.video, idempotency_key=f"p3d-upload-{video_sha}", sha256=video_sha)
                except ApiError as exc:
                    print(f"submit: the video was refused: {exc}", file=sys.stderr)
                    return 1
                state.update(v, sha256=video_sha, upload_id=up["id"], path=str(args.video))
            video_id = v["upload_id"]
        todo: dict[str, dict] = {}
        stems: dict[str, int] = {}
        for f in files:
            sha = sha256_file(f)
            key = job_key(sha, args.type, options, video_sha)
            if key in todo:
                continue  # the same content twice: one job
            entry = state.entry(key)
            name = f.stem if stems.get(f.stem, 0) == 0 else f"{f.stem}-{sha[:8]}"
            stems[f.stem] = stems.get(f.stem, 0) + 1
            if entry.get("path") != str(f) or "out_name" not in entry:
                state.update(entry, path=str(f), sha256=sha, out_name=entry.get("out_name", name))
            todo[key] = entry
        results = []
        with tqdm(total=len(todo), unit="job", desc="submit", disable=args.no_progress, file=sys.stderr) as bar, \
                ThreadPoolExecutor(max_workers=max(1, args.concurrency)) as pool:
            futures = [pool.submit(_process, client, state, k, e, args, options, video_id) for k, e in todo.items()]
            for fut in as_completed(futures):
                e = fut.result()
                results.append(e)
                bar.update(1)
                bar.set_postfix(ok=sum(r.get("status") == "succeeded" for r in results),
                                failed=sum(r.get("status") != "succeeded" for r in results))
    results.sort(key=lambda e: e["path"])
    rows = [("file", "job", "status", "result")]
    for e in results:
        if e.get("status") == "succeeded":
            detail = str(Path(args.out) / e["out_name"]) + f"/ ({len(e.get('downloaded', {}))} files)"
        else:
            err = e.get("error") or {}
            detail = f"{err.get('code', '?')}: {err.get('message', '')}"
        rows.append((e["path"], e.get("job_id") or "-", e.get("status") or "-", detail))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3])
    failed = [e for e in results if e.get("status") != "succeeded"]
    print(f"{len(results) - len(failed)} succeeded, {len(failed)} failed; state: {state.path}")
    for e in failed:
        err = e.get("error") or {}
        print(f"FAILED {e['path']}: {err.get('code', '?')}: {err.get('message', '')}", file=sys.stderr)
    return 1 if failed else 0
