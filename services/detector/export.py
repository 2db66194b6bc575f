"""ONNX export (opset >= 17, dynamic batch) with a parity check against torch."""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

import numpy as np
import torch

from .model.yolo import YOLO

log = logging.getLogger(__name__)


class ExportError(RuntimeError):
    """Export failed or the exported graph disagrees with torch; names the file."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = str(path), reason


def export_onnx(model: YOLO, path: str | Path, imgsz: int = 640, opset: int = 17, fuse: bool = True) -> Path:
    """Write ``model`` (eval mode, decoded output (B, 4 + nc, A)) as ONNX with a dynamic batch axis.

    What is exported is ``model.fuse()``: BatchNorm folded, ConvNeXt V2 blocks, EMA and DFL in
    their inference forms (check it against the unfused model with ``check_parity``);
    ``fuse=False`` exports the training-form modules as they are (for benchmarks). The model config
    and image size travel in the file's metadata (``cabbage_model_config``, ``cabbage_imgsz``), so
    the ONNX backend needs nothing else.
    """
    import onnx

    if opset < 17:
        raise ExportError(path, f"opset {opset} < 17 (LayerNormalization needs 17)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = model.cfg
    # a copy either way: the caller's model keeps its mode and device
    model = model.fuse() if fuse else copy.deepcopy(model).cpu().eval()
    dummy = torch.zeros(1, 3, imgsz, imgsz)
    with torch.no_grad():
        # The TorchScript-based exporter: the dynamo one needs onnxscript, which we do not ship.
        torch.onnx.export(model, (dummy,), str(path), opset_version=opset, dynamo=False,
                          input_names=["images"], output_names=["output0"],
                          dynamic_axes={"images": {0: "batch"}, "output0": {0: "batch"}})
    m = onnx.load(str(path))
    onnx.checker.check_model(m)
    for k, v in (("cabbage_model_config", json.dumps(cfg.model_dump())), ("cabbage_imgsz", str(imgsz))):
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(m, str(path))
    return path


def check_parity(model: YOLO, path: str | Path, imgsz: int = 640, batch: int = 2, tol: float = 1e-4,
                 seed: int = 0) -> dict[str, float]:
    """Compare torch and ONNX Runtime outputs on a seeded random batch (batch 2: the dynamic axis).

    Returns max abs differences: ``scores`` (class probabilities), ``boxes_px`` (pixels) and
    ``boxes`` (pixels / imgsz). Raises ``ExportError`` if ``scores`` or ``boxes`` exceeds ``tol``.
    Boxes are bounded after normalising by the image size because float32 spacing near 640 px is
    6.1e-5 px: an absolute 1e-4 px bound would be two rounding steps, not a parity test.
    """
    import onnxruntime as ort

    g = torch.Generator().manual_seed(seed)
    x = torch.rand(batch, 3, imgsz, imgsz, generator=g)
    with torch.no_grad():
        was_training = model.training
        ref = model.eval()(x).numpy()
        model.train(was_training)  # the caller's model comes back in the mode it was given
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    out = sess.run(None, {"images": x.numpy()})[0]
    if out.shape != ref.shape:
        raise ExportError(path, f"output shape {out.shape} != torch {ref.shape}")
    d = np.abs(out.astype(np.float64) - ref)
    res = {"scores": float(d[:, 4:].max()), "boxes_px": float(d[:, :4].max()),
           "boxes": float(d[:, :4].max() / imgsz)}
    if res["scores"] > tol or res["boxes"] > tol:
        raise ExportError(path, f"differs from torch beyond {tol:g}: {res}")
    return res
