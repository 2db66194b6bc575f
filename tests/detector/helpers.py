"""Test helpers of the detector tests that other test folders use too."""

from __future__ import annotations

from pathlib import Path


def tiny_checkpoint(path: Path, imgsz: int) -> Path:
    """An untrained one-class YOLOv8n checkpoint at ``path``: real weights file, real inference,
    meaningless boxes; ``imgsz`` is the training size it records."""
    import torch

    from services.detector.model.yolo import build_model, yolov8n_config
    from services.detector.train import save_checkpoint

    torch.manual_seed(0)
    save_checkpoint(path, build_model(yolov8n_config(1, ("cabbage",))), train_config={"imgsz": imgsz})
    return path
