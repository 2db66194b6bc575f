"""Tiny synthetic YOLO datasets written to tmp_path: coloured rectangles on noise."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tests run single-threaded: on a shared 2-core machine, torch's worker threads waiting on
    each other made the training tests 3.5x slower (measured: 38.6 s -> 11.2 s)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_yolo_dataset(root: Path, n_train: int = 8, n_val: int = 2, size: int = 64, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("val", n_val)):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            img = rng.integers(0, 60, (size, size, 3), dtype=np.uint8)
            lines = []
            for _ in range(2):
                c = int(rng.integers(0, 2))
                w, h = rng.integers(size // 5, size // 2, 2)
                x, y = rng.integers(0, size - w), rng.integers(0, size - h)
                img[y:y + h, x:x + w] = (0, 220, 0) if c == 0 else (0, 0, 220)
                lines.append(f"{c} {(x + w / 2) / size} {(y + h / 2) / size} {w / size} {h / size}")
            cv2.imwrite(str(root / "images" / split / f"{i}.png"), img)
            (root / "labels" / split / f"{i}.txt").write_text("\n".join(lines) + "\n")
    y = root / "data.yaml"
    y.write_text(yaml.safe_dump({"path": str(root), "train": "images/train", "val": "images/val",
                                 "names": {0: "green", 1: "red"}}))
    return y


@pytest.fixture
def tiny_data(tmp_path):
    return make_yolo_dataset(tmp_path / "ds", n_train=4)


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    """An untrained YOLOv8n checkpoint: real weights file, real inference, meaningless boxes."""
    from tests.detector.helpers import tiny_checkpoint

    return tiny_checkpoint(tmp_path_factory.mktemp("weights") / "tiny.pt", imgsz=64)
