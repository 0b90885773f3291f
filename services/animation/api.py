"""What the CLI and the animate worker call: the fitted motion, its report and the side-by-side preview MP4."""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Callable

from services.animation.animate import AnimateConfig, Cancelled, animate as fit
from services.animation.preview import write_preview
from services.rig.motion import Motion
from services.rig.rig import Rig

__all__ = ["Cancelled", "animate"]


def animate(mesh, rig: Rig, video_path, *, camera: str = "auto", fps: float = 10.0, max_seconds: float = 5.0,
            progress: Callable[[float], None] | None = None, should_cancel: Callable[[], bool] | None = None,
            workdir=None, config: AnimateConfig = AnimateConfig(), depth=None) -> tuple[Motion, dict, bytes]:
    """:func:`services.animation.animate.animate`, then the preview (input | our render) rendered into a
    temporary folder under ``workdir``. Returns (motion, report, preview MP4 bytes); ``progress`` gets 0..100
    (the fit 0..90, the preview 90..100); raises :class:`Cancelled` as the fit does, also while rendering."""

    def tick(value: float) -> None:
        if should_cancel is not None and should_cancel():
            raise Cancelled("cancelled")
        if progress is not None:
            progress(value)

    motion, report = fit(mesh, rig, video_path, camera=camera, fps=fps, max_seconds=max_seconds,
                         progress=lambda p: tick(0.9 * p), should_cancel=should_cancel, config=config, depth=depth)
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        path = Path(tmp) / "preview.mp4"
        info = write_preview(path, mesh, rig, motion, video_path, report["camera"], max_seconds=max_seconds,
                             side=config.work_side,
                             on_frame=lambda t: tick(90.0 + 10.0 * (t + 1) / max(motion.num_frames, 1)))
        report["preview"] = info
        return motion, report, path.read_bytes()
