"""A detector whose weights cannot serve says which setting to change and how."""

from pathlib import Path

import pytest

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
