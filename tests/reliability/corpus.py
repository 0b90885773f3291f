"""A corpus of hostile uploads: each item is (name, filename, bytes, expected outcomes).

``expect`` holds the acceptable outcomes: ``(status, code)`` of the problem+json at upload, or ``"job"`` for a
file that is accepted at upload and must then fail its job cleanly (a stable code other than internal_error) or
succeed. Everything is generated here, in memory and small (a few MiB at most): the bombs are small files that
*claim* or *decompress to* huge sizes.
"""
from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tests.helpers_gltf import pack_glb
from tests.helpers_zip import zip_bytes

REPO = Path(__file__).resolve().parents[2]
FISH_GLB = REPO / "examples" / "fish" / "fish.glb"
FISH_VIDEO = REPO / "examples" / "fish" / "input.mp4"

MESH_INVALID = (422, "mesh_invalid")
TOO_MANY_FACES = (422, "too_many_faces")
UNSUPPORTED = (415, "unsupported_media_type")
VIDEO_INVALID = (422, "video_invalid")
CLIP_TOO_LONG = (422, "clip_too_long")
JOB = "job"


@dataclass(frozen=True)
class Item:
    name: str
    filename: str
    data: bytes
    expect: tuple  # acceptable outcomes
    ok_filename: bool = False  # a valid file with a hostile file name: must be accepted, its name sanitised
    run_job: bool = True  # when accepted, also run its rig job (False only to keep the suite short)


def triangle_glb(positions=None, indices=None, *, index_count=None, position_count=None, images=None,
                 extra_binary: bytes = b"") -> bytes:
    """A one-primitive GLB; the counts can lie about the data."""
    pos = np.asarray(positions if positions is not None else [[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    idx = np.asarray(indices if indices is not None else [0, 1, 2], np.uint32)
    pb, ib = pos.tobytes(), idx.tobytes()
    binary = pb + ib + extra_binary
    finite = pos[np.isfinite(pos).all(axis=1)] if np.isfinite(pos).any() else np.zeros((1, 3))
    header = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
        "buffers": [{"byteLength": len(binary) + (-len(binary) % 4)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pb)},
                        {"buffer": 0, "byteOffset": len(pb), "byteLength": len(ib)}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "type": "VEC3", "count": position_count or len(pos),
             "min": finite.min(axis=0).tolist(), "max": finite.max(axis=0).tolist()},
            {"bufferView": 1, "componentType": 5125, "type": "SCALAR", "count": index_count or len(idx)}],
    }
    if images:
        header.update(images)
    return pack_glb(header, binary)


def png(width: int, height: int, idat: bytes) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def zlib_bomb(raw_bytes: int) -> bytes:
    """zlib data of ``raw_bytes`` zero bytes (about 1000:1), built in 1 MiB steps without the raw data in memory."""
    z, zero, out = zlib.compressobj(9), bytes(1 << 20), []
    for _ in range(raw_bytes >> 20):
        out.append(z.compress(zero))
    out.append(z.flush())
    return b"".join(out)


def textured_glb(image: bytes) -> bytes:
    """A textured triangle whose embedded PNG is ``image``."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    idx = np.array([0, 1, 2], np.uint32)
    pb, ub, ib = pos.tobytes(), uv.tobytes(), idx.tobytes()
    img_off = len(pb) + len(ub) + len(ib)
    binary = pb + ub + ib + image
    header = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0}], "images": [{"bufferView": 3, "mimeType": "image/png"}],
        "buffers": [{"byteLength": len(binary) + (-len(binary) % 4)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pb)},
                        {"buffer": 0, "byteOffset": len(pb), "byteLength": len(ub)},
                        {"buffer": 0, "byteOffset": len(pb) + len(ub), "byteLength": len(ib)},
                        {"buffer": 0, "byteOffset": img_off, "byteLength": len(image)}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "type": "VEC3", "count": 3, "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "type": "VEC2", "count": 3},
            {"bufferView": 2, "componentType": 5125, "type": "SCALAR", "count": 3}],
    }
    return pack_glb(header, binary)


def video(width: int, height: int, frames: int, *, last_pts_s: int | None = None, codec: str = "mpeg4") -> bytes:
    """A tiny MP4 at 1 fps; with ``last_pts_s`` the last frame is stamped that far in (a 2-hour claim in 2 KiB)."""
    from fractions import Fraction

    import av

    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as out:
        stream = out.add_stream(codec, rate=1)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for i in range(frames):
            frame = av.VideoFrame.from_ndarray(np.full((height, width, 3), 40 * i % 255, np.uint8), format="rgb24")
            frame.pts = last_pts_s if (last_pts_s and i == frames - 1) else i
            frame.time_base = Fraction(1, 1)
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return buf.getvalue()


CUBE_OBJ = (b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n"
            b"f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n")


def build() -> list[Item]:
    fish = FISH_GLB.read_bytes()
    mp4 = FISH_VIDEO.read_bytes()
    items = [
        Item("zero_byte", "empty.glb", b"", (UNSUPPORTED,)),
        Item("truncated_glb_header", "t.glb", fish[:10], (UNSUPPORTED, MESH_INVALID)),
        Item("truncated_glb_half", "t.glb", fish[: len(fish) // 2], (MESH_INVALID,)),
        Item("wrong_magic_glb", "x.glb", b"glTX" + fish[4:], (UNSUPPORTED,)),
        Item("random_bytes", "r.glb", np.random.default_rng(0).bytes(4096), (UNSUPPORTED,)),
        Item("glb_length_lies", "l.glb", fish[:8] + struct.pack("<I", 1 << 31) + fish[12:], (MESH_INVALID,)),
        Item("glb_index_out_of_range", "i.glb", triangle_glb(indices=[0, 1, 7]), (MESH_INVALID,)),
        Item("glb_absurd_index_count", "c.glb", triangle_glb(index_count=3 * 10_000_000), (MESH_INVALID, TOO_MANY_FACES)),
        Item("glb_absurd_position_count", "p.glb", triangle_glb(position_count=2_000_000_000), (MESH_INVALID, TOO_MANY_FACES)),
        Item("glb_nan_vertex", "n.glb", triangle_glb(positions=[[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), (MESH_INVALID,)),
        Item("glb_inf_vertex", "f.glb", triangle_glb(positions=[[0, 0, 0], [np.inf, 0, 0], [0, 1, 0]]), (MESH_INVALID,)),
        Item("obj_nan_vertex", "n.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", (MESH_INVALID,)),
        Item("obj_inf_vertex", "f.obj", b"v 0 0 0\nv 1e999 0 0\nv 0 1 0\nf 1 2 3\n", (MESH_INVALID,)),
        Item("obj_face_out_of_range", "o.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99\n", (MESH_INVALID,)),
        Item("degenerate_all_same_point", "d.obj", b"v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\nf 1 3 2\n", (MESH_INVALID, JOB)),
        Item("degenerate_collinear", "d.obj", b"v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n", (MESH_INVALID, JOB)),
        Item("ply_claims_10M_faces", "big.ply",
             b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
             b"property float z\nelement face 10000000\nproperty list uchar int vertex_indices\nend_header\n"
             + np.zeros(9, np.float32).tobytes() + b"\x03" + np.array([0, 1, 2], np.int32).tobytes(),
             (TOO_MANY_FACES, MESH_INVALID)),
        Item("obj_1_1M_faces_over_limit", "big.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 1_100_000,
             (TOO_MANY_FACES,)),
        Item("stl_claims_10M_faces", "big.stl", b"\0" * 80 + struct.pack("<I", 10_000_000) + b"\0" * 50,
             (TOO_MANY_FACES, MESH_INVALID, UNSUPPORTED)),  # binary STL has no magic: not sniffed as STL
        Item("png_dimension_bomb_in_glb", "bomb.glb", textured_glb(png(60000, 60000, zlib.compress(b"\0" * 1000))),
             (MESH_INVALID, JOB)),
        Item("png_zlib_bomb_in_glb", "zbomb.glb", textured_glb(png(8000, 8000, zlib_bomb(8000 * (8000 * 3 + 1)))),
             (MESH_INVALID, JOB)),
        Item("gzip_bomb_as_mesh", "bomb.obj.gz", b"\x1f\x8b\x08\x00" + zlib_bomb(64 << 20), (UNSUPPORTED,)),
        Item("zip_magic_then_garbage", "m.zip", b"PK\x03\x04" + zlib_bomb(32 << 20), (MESH_INVALID,)),
        Item("zip_bomb_beside_a_model", "bomb.zip", zip_bytes({"m.obj": CUBE_OBJ, "t.png": bytes(64 << 20)}),
             (MESH_INVALID,)),
        Item("zip_path_traversal", "up.zip", zip_bytes({"../../m.obj": CUBE_OBJ}), (MESH_INVALID,)),
        Item("zip_of_two_models", "two.zip", zip_bytes({"a.obj": CUBE_OBJ, "b.obj": CUBE_OBJ}), (MESH_INVALID,)),
        Item("zip_of_a_model", "ok.zip", zip_bytes({"dir/m.obj": CUBE_OBJ}), (JOB,)),
        Item("png_as_video", "clip.mp4", png(64, 64, zlib.compress(b"\0" * (64 * 193))), (UNSUPPORTED,)),
        Item("jpeg_as_video", "clip.mp4", b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"\0" * 200, (UNSUPPORTED,)),
        Item("mp4_claims_2_hours", "long.mp4", video(64, 64, 3, last_pts_s=7200), (CLIP_TOO_LONG,)),
        Item("mp4_too_large_frame", "wide.mp4", video(2560, 1440, 1), (CLIP_TOO_LONG,)),
        Item("mp4_truncated", "cut.mp4", mp4[: len(mp4) // 3], (VIDEO_INVALID, JOB)),
        Item("mp4_only_header", "head.mp4", mp4[:64], (VIDEO_INVALID,)),
        Item("mp4_single_frame", "one.mp4", video(64, 64, 1), (JOB,)),
    ]
    for name, filename in [("path_traversal_name", "../../../../etc/passwd.obj"),
                           ("absolute_path_name", "/etc/shadow"),
                           ("windows_path_name", "..\\..\\windows\\system32\\cube.obj"),
                           ("unicode_name", "模型🐟 ﬁsh\u202egpj.obj"),
                           ("control_chars_name", "cube\x00\r\n.obj"),
                           ("very_long_name", "a" * 5000 + ".obj"),
                           ("dot_name", "..")]:
        items.append(Item(name, filename, CUBE_OBJ, (JOB, (400, "invalid_request")), ok_filename=True,
                          run_job=name == "path_traversal_name"))
    return items


def run(out_dir: Path) -> dict:
    """Upload every item to an embedded app (real job store and blob store, broker recorded); run the rig job of
    every accepted mesh in this process, as a worker would. Returns {item: outcome} and the peak RSS."""
    import resource
    import time

    from fastapi.testclient import TestClient

    from api.app import create_app
    from services.pipeline import flow
    from services.pipeline.backend import open_backend
    from services.pipeline.runner import execute_stage
    from services.settings import Limits, Settings

    settings = Settings(data_dir=out_dir / "data", database_url=None, redis_url=None, s3_endpoint_url=None,
                        limits=Limits(upload_bytes=32 << 20, request_rate_per_s=0, active_jobs_per_tenant=1000))
    backend = open_backend(settings)
    enqueued = []
    app = create_app(settings, backend=backend, enqueue=lambda j, s: enqueued.append((j, s)), broker_ping=lambda: None)
    results = {}
    with TestClient(app) as client:
        for item in build():
            t = time.monotonic()
            r = client.post("/v1/uploads", files={"file": (item.filename, item.data)})
            res = {"status": r.status_code, "content_type": r.headers.get("content-type", ""),
                   "upload_s": round(time.monotonic() - t, 3)}
            body = r.json() if r.content else {}
            res["code"] = body.get("code")
            if r.status_code == 201:
                res["kind"], res["filename"] = body["kind"], body.get("filename")
                if body["kind"] in ("mesh", "rig") and item.run_job:
                    j = client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": body["id"]}})
                    res["job_create"] = j.status_code
                    if j.status_code == 202:
                        job_id, stage = j.json()["id"], flow.first_stage("rig")
                        t = time.monotonic()
                        while stage is not None:
                            stage = execute_stage(backend, job_id, stage)
                        job = client.get(f"/v1/jobs/{job_id}").json()
                        res["job"] = {"status": job["status"], "error": job["error"], "run_s": round(time.monotonic() - t, 2)}
            results[item.name] = res
    return {"results": results, "max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


if __name__ == "__main__":
    import sys

    report = run(Path(sys.argv[1]))
    Path(sys.argv[2]).write_text(json.dumps(report, indent=1))
