"""A detector whose weights cannot serve says which setting to change and how."""

from pathlib import Path

import pytest
import torch

from services.detector.service import DetectorSettings, ModelLoadError, load_model
from shared.testing import REPO

SHIPPED = REPO / "services/detector/weights"


@pytest.mark.parametrize("kw, needle", [
    ({"weights": "runs/none/weights/best.onnx"},
     "no such file (CABBAGE_WEIGHTS; a relative path is from the working directory, {cwd})"),
    ({"weights": "/nonexistent/best.onnx"}, "best.onnx: no such file (CABBAGE_WEIGHTS)"),
    ({"weights": str(SHIPPED / "scew-yolov8.pt")},
     "backend onnx needs a .onnx file, not .pt (export it with `cabbage export --weights "),
    ({"backend": "torch", "weights": str(SHIPPED / "scew-yolov8.onnx")},
     "backend torch needs a .pt file, not .onnx (set CABBAGE_BACKEND=onnx)"),
])
def test_unusable_weights_name_the_setting_and_the_fix(kw, needle):
    with pytest.raises(ModelLoadError) as err:
        load_model(DetectorSettings(**kw))
    assert needle.format(cwd=Path.cwd()) in str(err.value), err.value


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is there: the torch backend runs on it")
def test_a_cuda_device_without_cuda_names_the_setting_and_the_way_out():
    with pytest.raises(ModelLoadError) as err:
        load_model(DetectorSettings(backend="torch", device="cuda:0"))
    why = ("this torch is a CPU-only build: the image needs a CUDA torch" if torch.version.cuda is None
           else "no CUDA device is visible to this process")
    assert f"CABBAGE_DEVICE=cuda:0, but {why}" in str(err.value) and "CABBAGE_DEVICE=cpu" in str(err.value), err.value
