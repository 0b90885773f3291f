"""A monocular depth model the user supplies as an ONNX file (Depth Anything, MiDaS, DPT and the like), run with
onnxruntime on the video's frames. Nothing is downloaded or bundled.

Such models take one RGB image, normalised with the ImageNet statistics, as NCHW float32 and return relative
disparity (larger is nearer) known up to a scale and shift; that is all the optimiser's depth term
(:func:`services.animation.losses.depth_term`) uses. A model that returns depth is read with ``output="depth"``
and inverted. A dynamic input size is set from ``side`` (the long side, rounded to a multiple of 14 for ViT
patches, the frames' aspect ratio kept); a fixed one is used as it is.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class DepthModelError(ValueError):
    """The file is not an ONNX model of the expected form (one image in, one single-channel map out)."""


@dataclass(frozen=True)
class DepthModelConfig:
    side: int = 518             # long side of a dynamic input (Depth Anything's default)
    multiple: int = 14          # dynamic input sizes are rounded to this
    output: str = "disparity"   # or "depth"
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    threads: int = 1


class DepthModel:
    """``DepthModel(path)(frames (T, H, W, 3) uint8 RGB) -> (T, H, W) float32`` disparity, at the frames' size."""

    def __init__(self, path: str | Path, config: DepthModelConfig = DepthModelConfig()):
        import onnxruntime as ort

        if config.output not in ("disparity", "depth"):
            raise ValueError(f"output must be 'disparity' or 'depth', not {config.output!r}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = config.threads
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own Fail / InvalidGraph / NoSuchFile classes
            raise DepthModelError(f"{Path(path).name}: not a loadable ONNX model ({e})") from None
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        shape = inputs[0].shape if len(inputs) == 1 else []
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):  # a symbolic channel count is fine
            raise DepthModelError(f"{Path(path).name}: expected one (N, 3, H, W) image input, got "
                                  f"{[(i.name, i.shape) for i in inputs]}")
        if len(outputs[0].shape) not in (3, 4):
            raise DepthModelError(f"{Path(path).name}: expected a (N, H, W) or (N, 1, H, W) output, got "
                                  f"{outputs[0].shape}")
        self.input_name = inputs[0].name
        h, w = inputs[0].shape[2:]
        self.fixed = (w, h) if isinstance(h, int) and isinstance(w, int) else None
        self.config = config

    def input_size(self, width: int, height: int) -> tuple[int, int]:
        """(W, H) of the network input for frames of ``width`` x ``height``."""
        if self.fixed is not None:
            return self.fixed
        c = self.config
        scale = c.side / max(width, height)
        return tuple(max(c.multiple, int(round(s * scale / c.multiple)) * c.multiple) for s in (width, height))

    def __call__(self, frames: np.ndarray, on_frame: Callable[[int], None] | None = None) -> np.ndarray:
        T, H, W = frames.shape[:3]
        size = self.input_size(W, H)
        mean = np.asarray(self.config.mean, np.float32)
        std = np.asarray(self.config.std, np.float32)
        out = np.empty((T, H, W), np.float32)
        for t, frame in enumerate(frames):
            x = cv2.resize(frame, size, interpolation=cv2.INTER_AREA if size[0] < W else cv2.INTER_CUBIC)
            x = ((x.astype(np.float32) / 255.0 - mean) / std).transpose(2, 0, 1)[None]
            y = self.session.run(None, {self.input_name: np.ascontiguousarray(x)})[0]
            y = np.asarray(y, np.float32).reshape(y.shape[-2:])
            if self.config.output == "depth":
                y = 1.0 / np.maximum(y, 1e-6)
            out[t] = cv2.resize(np.nan_to_num(y, nan=0.0, posinf=0.0, neginf=0.0), (W, H),
                                interpolation=cv2.INTER_LINEAR)
            if on_frame is not None:
                on_frame(t)
        return out
