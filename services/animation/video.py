"""Read a video file (mp4, mov, webm, ... through PyAV) or a folder of frames, resampled to a target frame rate;
write frames as an H.264 MP4.

Frame k of the result is the source frame whose timestamp is nearest to k / fps, for k / fps < max_seconds.
"""
from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")


class VideoError(ValueError):
    """An unreadable, empty or out-of-limits video; the message says which."""


@dataclass
class Clip:
    """frames (T, H, W, 3) uint8 RGB at ``fps``; ``source_size`` (width, height) before any downscale;
    ``source_index`` (T,) which source frame each frame is; ``source_frames`` (S, H, W, 3) every source frame up
    to the last one used, when asked for (trackers do better at the source rate)."""

    frames: np.ndarray
    fps: float
    source_fps: float
    source_size: tuple[int, int]
    source_index: np.ndarray
    source_frames: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])


def read_clip(path, *, fps: float = 10.0, max_seconds: float = 5.0, max_side: int = 512,
              frames_fps: float | None = None, max_source_side: int = 8192, keep_source: bool = False) -> Clip:
    """Decode ``path`` and resample it to ``fps`` for at most ``max_seconds``.

    A folder is read as its image files in name order, played at ``frames_fps`` (default: ``fps``).
    Frames whose longer side exceeds ``max_side`` are downscaled (area filter) as they are decoded.
    Raises :class:`VideoError`.
    """
    if not fps > 0 or not max_seconds > 0:
        raise VideoError("fps and max_seconds must be positive")
    path = Path(path)
    source_size: list[tuple[int, int]] = []

    def shrink(img: np.ndarray) -> np.ndarray:
        h, w = img.shape[:2]
        if not source_size:
            if max(h, w) > max_source_side:
                raise VideoError(f"frames are {w}x{h}, above the {max_source_side}-pixel limit")
            source_size.append((w, h))
        elif (w, h) != source_size[0]:
            raise VideoError(f"a frame is {w}x{h}, unlike the first frame")
        scale = min(1.0, max_side / max(h, w))
        if scale == 1.0:
            return img
        return cv2.resize(img, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)

    if path.is_dir():
        times, images, src_fps = _read_folder(path, frames_fps or fps, max_seconds, shrink)
    elif path.is_file():
        times, images, src_fps = _read_file(path, max_seconds, shrink)
    else:
        raise VideoError(f"{path} does not exist")
    if not images:
        raise VideoError(f"{path} has no frames")
    times = np.asarray(times)
    wanted = np.arange(0.0, min(max_seconds, times[-1] + 0.5 / src_fps), 1.0 / fps)
    wanted = wanted[wanted < max_seconds - 1e-9]
    index = np.abs(times[None, :] - wanted[:, None]).argmin(axis=1)
    frames = np.stack([images[i] for i in index])
    source = np.stack(images[: index[-1] + 1]) if keep_source else None
    return Clip(frames, float(fps), float(src_fps), source_size[0], index, source)


def _read_file(path: Path, max_seconds: float, shrink) -> tuple[list[float], list[np.ndarray], float]:
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoError(f"{path} has no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            rate = float(stream.average_rate or stream.guessed_rate or 30)
            times, images = [], []
            for frame in container.decode(stream):
                t = float(frame.time) if frame.time is not None else len(times) / rate
                if times and t < times[-1]:  # out-of-order timestamps: fall back to frame counting
                    t = len(times) / rate
                if t >= max_seconds + 1.0 / rate:
                    break
                times.append(t)
                images.append(shrink(frame.to_ndarray(format="rgb24")))
    except av.error.FFmpegError as e:
        raise VideoError(f"cannot decode {path}: {e}") from e
    if times:
        times = [t - times[0] for t in times]
    return times, images, rate


def _read_folder(path: Path, rate: float, max_seconds: float, shrink) -> tuple[list[float], list[np.ndarray], float]:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
    files = files[: int(np.ceil(max_seconds * rate)) + 1]
    images = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise VideoError(f"cannot read frame {f}")
        images.append(shrink(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
    return [i / rate for i in range(len(images))], images, rate


def write_video(path, frames: np.ndarray, fps: float, *, crf: int = 18) -> None:
    """Encode frames (T, H, W, 3) uint8 RGB as H.264 (yuv420p, so sides are cropped to even sizes)."""
    T, H, W = frames.shape[:3]
    H2, W2 = H - H % 2, W - W % 2
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height, stream.pix_fmt = W2, H2, "yuv420p"
        stream.options = {"crf": str(crf)}
        for f in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f[:H2, :W2]), format="rgb24")))
        container.mux(stream.encode(None))
