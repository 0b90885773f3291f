"""Probe an uploaded file before any job may use it: sniff its type from content, parse it, check the limits.

Runs in the API (so bad input is refused before a job is accepted) and costs one parse of the file.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from services.settings import Limits

MEDIA_TYPES = {
    "glb": "model/gltf-binary", "gltf": "model/gltf+json", "obj": "model/obj", "ply": "application/x-ply",
    "stl": "model/stl", "zip": "application/zip", "mp4": "video/mp4", "mov": "video/quicktime", "webm": "video/webm",
}


class InputRejected(ValueError):
    """``code`` is one of the API's stable problem codes."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class ProbedInput:
    kind: str  # "mesh" | "rig" (a skinned glTF, usable as a mesh too) | "video"
    format: str
    media_type: str
    metadata: dict


def sniff_video(head: bytes) -> str | None:
    if len(head) >= 12 and head[4:8] == b"ftyp":
        return "mov" if head[8:10] == b"qt" else "mp4"
    if head[:4] == b"\x1a\x45\xdf\xa3":
        return "webm"
    return None


def probe_video(path: Path, fmt: str, limits: Limits) -> ProbedInput:
    import av

    try:
        with av.open(str(path)) as container:
            streams = container.streams.video
            if not streams:
                raise InputRejected("video_invalid", "the file has no video stream")
            stream = streams[0]
            first = next(container.decode(stream), None)
            if first is None:
                raise InputRejected("video_invalid", "no frame could be decoded")
            width, height = first.width, first.height
            if stream.duration is not None and stream.time_base is not None:
                seconds = float(stream.duration * stream.time_base)
            elif container.duration is not None:
                seconds = container.duration / 1e6
            else:
                seconds = 0.0
            rate = float(stream.average_rate or stream.guessed_rate or 0) or None
            frames = stream.frames or (int(round(seconds * rate)) if rate else 0)
    except InputRejected:
        raise
    except Exception as exc:  # av raises many error types for broken containers
        raise InputRejected("video_invalid", f"the video cannot be decoded: {exc}") from None
    if seconds > limits.video_seconds:
        raise InputRejected("clip_too_long", f"the video lasts {seconds:.1f} s; the limit is {limits.video_seconds:g} s")
    if width * height > limits.video_pixels:
        raise InputRejected("clip_too_long", f"the video is {width}x{height}; the limit is {limits.video_pixels} pixels per frame")
    meta = {"width": width, "height": height, "seconds": round(seconds, 3), "fps": rate, "frames": frames}
    return ProbedInput("video", fmt, MEDIA_TYPES[fmt], meta)


def probe_mesh(path: Path, fmt: str, limits: Limits) -> ProbedInput:
    from services.assets.errors import AssetError
    from services.assets.mesh_io import load_mesh

    try:
        mesh = load_mesh(path, file_type=fmt, max_vertices=limits.mesh_vertices, max_faces=limits.mesh_faces)
    except AssetError as exc:
        code = "too_many_faces" if exc.code == "mesh_too_large" else "mesh_invalid"
        raise InputRejected(code, str(exc)) from None
    kind, meta = "mesh", {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces))}
    if fmt in ("glb", "gltf"):
        from services.assets.gltf_reader import split_gltf

        if split_gltf(path.read_bytes())[0].get("skins"):
            kind = "rig"
    return ProbedInput(kind, fmt, MEDIA_TYPES[fmt], meta)


def probe_upload(path: Path, limits: Limits) -> ProbedInput:
    from services.assets.mesh_io import sniff_format

    with open(path, "rb") as f:
        head = f.read(4096)
    if not head:
        raise InputRejected("unsupported_media_type", "the file is empty")
    video = sniff_video(head)
    if video:
        return probe_video(path, video, limits)
    fmt = sniff_format(head)
    if fmt is None:
        raise InputRejected("unsupported_media_type",
                            "the file is not a GLB, glTF, OBJ, PLY, STL, a ZIP of one of them with its textures, "
                            "MP4, MOV or WebM")
    return probe_mesh(path, fmt, limits)
