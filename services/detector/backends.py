"""Inference backends behind one interface: ``predict(images) -> list[Prediction]`` in original pixels.

``TorchBackend`` runs a checkpoint, ``OnnxBackend`` an exported file through ONNX Runtime. Both
share the letterbox pre-processing and the decode / NMS / un-letterbox post-processing, which are
NumPy: torch is imported only by the torch backend, so an ONNX detector starts without it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .model.config import ModelConfig
from .nms import postprocess

if TYPE_CHECKING:
    import torch

    from .model.yolo import YOLO

PAD_VALUE = 114  # the letterbox's grey, as YOLOv8's (training pads with it too: data.py)


class BackendError(ValueError):
    """A model file or an input image is unusable; names it and why."""

    def __init__(self, what: str, reason: str) -> None:
        super().__init__(f"{what}: {reason}")
        self.what, self.reason = what, reason


@dataclass
class Prediction:
    """Detections of one image: xyxy boxes in the image's own pixels, scores, class ids."""

    boxes: np.ndarray  # (N, 4) float32
    scores: np.ndarray  # (N,) float32
    classes: np.ndarray  # (N,) int64


def letterbox_size(width: int, height: int, imgsz: int) -> tuple[int, int]:
    """(width, height) a ``width`` x ``height`` image is resized to inside the ``imgsz`` letterbox."""
    r = min(imgsz / height, imgsz / width)
    # at least one pixel: a 20000x1 frame would round to a height of 0, which cv2.resize refuses
    # with a cv2.error that no caller expects (it ended the detector's worker)
    return max(1, round(width * r)), max(1, round(height * r))


def jpeg_reduction(width: int, height: int, imgsz: int) -> int:
    """The largest JPEG decode reduction (8, 4 or 2; else 1) that leaves a ``width`` x ``height``
    frame at least as large as the letterbox draws it: the model sees the same pixel count, each
    an average over the reduced block instead of a bilinear pick among the frame's."""
    nw, nh = letterbox_size(width, height, imgsz)
    return next((r for r in (8, 4, 2) if -(-width // r) >= nw and -(-height // r) >= nh), 1)


def preprocess(images: list[np.ndarray], imgsz: int) -> tuple[np.ndarray, np.ndarray]:
    """BGR uint8 images -> (B, 3, imgsz, imgsz) float32 RGB in [0, 1], and per image (x ratio, y ratio,
    pad_w, pad_h).

    One resize per image (OpenCV), then a single vectorised pad/transpose/scale for the batch.
    """
    batch = np.full((len(images), imgsz, imgsz, 3), PAD_VALUE, np.uint8)
    meta = np.zeros((len(images), 4), np.float64)
    for i, img in enumerate(images):
        if (not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0
                or (img.ndim == 3 and img.shape[2] not in (3, 4)) or img.dtype != np.uint8):
            raise BackendError(f"image {i}", f"expected a non-empty HxW, HxWx3 or HxWx4 uint8 array, got "
                                             f"{getattr(img, 'shape', type(img).__name__)}"
                                             f"{' ' + str(img.dtype) if isinstance(img, np.ndarray) else ''}")
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        h, w = img.shape[:2]
        nw, nh = letterbox_size(w, h, imgsz)
        top, left = (imgsz - nh) // 2, (imgsz - nw) // 2
        batch[i, top:top + nh, left:left + nw] = cv2.resize(img[..., :3], (nw, nh), interpolation=cv2.INTER_LINEAR)
        meta[i] = (nw / w, nh / h, left, top)  # each axis by its own resize (as training scales labels)
    x = np.ascontiguousarray(batch[..., ::-1].transpose(0, 3, 1, 2), dtype=np.float32) / 255.0
    return x, meta


def finish(pred: np.ndarray | torch.Tensor, meta: np.ndarray, shapes: list[tuple[int, int]], conf: float, iou: float,
           max_det: int) -> list[Prediction]:
    """NMS, then undo the letterbox: boxes back to each image's pixels, clipped to it."""
    out = []
    for d, (rx, ry, pw, ph), (h, w) in zip(postprocess(pred, conf, iou, max_det), meta, shapes):
        boxes = (d[:, :4] - np.array([pw, ph, pw, ph])) / np.array([rx, ry, rx, ry])
        boxes = np.clip(boxes, 0, np.array([w, h, w, h], np.float64))
        # a box wholly in the letterbox padding is clipped to nothing: not a detection
        keep = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        out.append(Prediction(boxes[keep].astype(np.float32), d[keep, 4].astype(np.float32),
                              d[keep, 5].astype(np.int64)))
    return out


class Backend:
    """Shared ``predict``; subclasses implement ``_forward(x) -> (B, 4 + nc, A)`` (array or tensor)."""

    imgsz: int
    names: tuple[str, ...]

    def __init__(self, conf: float = 0.25, iou: float = 0.7, max_det: int = 300) -> None:
        self.conf, self.iou, self.max_det = conf, iou, max_det

    def _forward(self, x: np.ndarray) -> np.ndarray | torch.Tensor:
        raise NotImplementedError

    def predict(self, images: list[np.ndarray]) -> list[Prediction]:
        """Detect objects in BGR images of any size; boxes come back in each image's pixels."""
        if not images:
            return []
        x, meta = preprocess(images, self.imgsz)
        return finish(self._forward(x), meta, [im.shape[:2] for im in images], self.conf, self.iou, self.max_det)


class TorchBackend(Backend):
    """PyTorch eager inference of a ``YOLO`` model, fused for inference (``YOLO.fuse``)."""

    def __init__(self, model: YOLO, imgsz: int = 640, device: str = "cpu", **kw) -> None:
        super().__init__(**kw)
        self.model = model.eval().to(device).fuse()
        self.imgsz, self.device, self.names = imgsz, device, model.cfg.names

    @classmethod
    def from_checkpoint(cls, path: str | Path, imgsz: int | None = None, **kw) -> TorchBackend:
        from .train import load_checkpoint

        model, ck = load_checkpoint(path)
        return cls(model, imgsz or ck.get("train_config", {}).get("imgsz", 640), **kw)

    def _forward(self, x: np.ndarray) -> torch.Tensor:
        import torch

        with torch.no_grad():
            return self.model(torch.from_numpy(x).to(self.device)).cpu()


def ort_session_options(threads: int = 0):
    """ONNX Runtime session options of the ONNX backend (the benchmark times the same)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    # All graph rewrites (ORT's default, stated): BatchNorm into Conv, x * sigmoid(x) into
    # QuickGelu, the erf GELU into Gelu, convs in its blocked NCHWc layout. The pool threads spin
    # a moment after each parallel section (ORT's default, kept): a 640 px SCEW-YOLOv8 forward has
    # a few hundred of them, and waking a sleeping thread for each measured 47 -> 57 ms on 2 threads.
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    return so


class OnnxBackend(Backend):
    """ONNX Runtime inference of a file written by ``export_onnx``."""

    def __init__(self, path: str | Path, threads: int = 0, **kw) -> None:
        import onnxruntime as ort

        super().__init__(**kw)
        try:
            self.session = ort.InferenceSession(str(path), ort_session_options(threads),
                                                providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own untyped Fail/InvalidGraph exceptions
            raise BackendError(str(path), f"ONNX Runtime cannot load it ({e})") from e
        meta = self.session.get_modelmeta().custom_metadata_map
        if "cabbage_model_config" not in meta:
            raise BackendError(str(path), "no cabbage_model_config metadata: not exported by cabbage export")
        try:
            self.cfg = ModelConfig(**json.loads(meta["cabbage_model_config"]))
            self.imgsz = int(meta.get("cabbage_imgsz", 640))
        except (ValueError, TypeError) as e:  # JSON, pydantic's ValidationError, int() all ValueErrors
            raise BackendError(str(path), f"bad cabbage metadata ({str(e).splitlines()[0]})") from e
        self.names = self.cfg.names
        shape = self.session.get_inputs()[0].shape
        if len(shape) == 4 and all(isinstance(d, int) for d in shape[2:]) and tuple(shape[2:]) != (self.imgsz,) * 2:
            raise BackendError(str(path), f"its graph takes {shape[2]}x{shape[3]} input, its metadata says "
                                          f"{self.imgsz}: export it again")

    def _forward(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {"images": x})[0]


def load_backend(path: str | Path, **kw) -> Backend:
    """A checkpoint (.pt) gives a TorchBackend, an .onnx file an OnnxBackend."""
    path = Path(path)
    if not path.exists():
        raise BackendError(str(path), "no such file")
    if path.suffix == ".onnx":
        return OnnxBackend(path, **{k: v for k, v in kw.items() if k != "device"})
    return TorchBackend.from_checkpoint(path, **{k: v for k, v in kw.items() if k != "threads"})
