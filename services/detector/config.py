"""Training configuration (pydantic only, so the CLI can build its flags without importing torch)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict


class TrainConfig(BaseModel):
    """Hyper-parameters; Ultralytics' defaults unless said otherwise. Stored in every checkpoint."""

    model_config = ConfigDict(extra="forbid")

    data: str
    model: str = "yolov8n"  # yolov8n | scew | ablation-<1..16>
    out: str = "runs/train"
    epochs: int = 100
    imgsz: int = 640
    batch: int = 16
    nbs: int = 64  # nominal batch: gradients accumulate to it, weight decay scales with it
    optimizer: Literal["sgd", "adamw"] = "sgd"
    lr0: float = 0.01
    lrf: float = 0.01
    momentum: float = 0.937
    weight_decay: float = 5e-4
    warmup_epochs: float = 3.0
    warmup_min_iters: int = 100
    warmup_momentum: float = 0.8
    warmup_bias_lr: float = 0.1
    close_mosaic: int = 10
    mosaic: float = 1.0
    translate: float = 0.1
    scale: float = 0.5
    fliplr: float = 0.5
    hsv_h: float = 0.015
    hsv_s: float = 0.7
    hsv_v: float = 0.4
    ema_decay: float = 0.9999
    ema_tau: float = 2000.0
    seed: int = 0
    device: str = "cpu"
    threads: int = 0  # torch threads on CPU, 0 = leave as is
    val_conf: float = 0.001
    val_iou: float = 0.7
    max_batches: int = 0  # >0: stop each epoch after this many batches (smoke runs)
    weights: str | None = None  # start from this checkpoint's weights (fine-tuning), not from scratch
