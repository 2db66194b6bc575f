"""A detector whose weights cannot serve says which setting to change and how."""

from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from services.detector.devices import cuda_unusable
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
    why = ("this torch is a CPU-only build: install a CUDA one" if torch.version.cuda is None
           else "no CUDA device is visible to this process")
    assert f"CABBAGE_DEVICE=cuda:0, but {why}" in str(err.value) and "CABBAGE_DEVICE=cpu" in str(err.value), err.value


class _CudaBuild:
    """The parts of the torch module `cuda_unusable` reads, as a CUDA build of torch shows them on a
    machine whose driver says ``init_error`` (None: ``devices`` GPUs answer)."""

    def __init__(self, cuda: str | None, init_error: str | None = None, devices: int = 0, hip: str | None = None):
        self.version = SimpleNamespace(cuda=cuda, hip=hip)

        def init():
            if init_error:
                raise RuntimeError(init_error)

        self.cuda = SimpleNamespace(is_available=lambda: devices > 0, init=init, device_count=lambda: devices)


@pytest.mark.parametrize("build, device, needles", [
    (_CudaBuild(None), "cuda:0", ["this torch is a CPU-only build: install a CUDA one"]),
    # torch 2.13.0 from PyPI (cu130) in a container started without a GPU: its own words first
    (_CudaBuild("13.0", "Found no NVIDIA driver on your system. Please check that you have an NVIDIA GPU"), "cuda",
     [("Found no NVIDIA driver on your system (this torch is built for CUDA 13.0, which needs NVIDIA driver 580.65 "
       "or newer; in a container, the engine needs the NVIDIA Container Toolkit"), "--gpus all", "nvidia-smi"]),
    (_CudaBuild("12.6", "The NVIDIA driver on your system is too old (found version 11040). Please update"), "cuda:0",
     [("The NVIDIA driver on your system is too old (found version 11040) (this torch is built for CUDA 12.6, "
       "which needs NVIDIA driver 525.60 or newer")]),
    (_CudaBuild("11.8", None), "cuda:0", [("no CUDA device is visible to this process (this torch is built for CUDA "
                                           "11.8; in a container")]),
    (_CudaBuild("13.0", devices=1), "cuda:1", ["this process sees one CUDA device, cuda:0"]),
    (_CudaBuild("13.0", devices=2), "cuda:2", ["this process sees 2 CUDA devices, cuda:0 to cuda:1"]),
])
def test_why_a_cuda_device_cannot_run_names_the_cause(build, device, needles):
    why = cuda_unusable(build, device)
    assert why and all(n in why for n in needles), why


def test_a_usable_or_cpu_device_has_no_complaint():
    assert cuda_unusable(_CudaBuild("13.0", devices=2), "cuda:1") is None
    assert cuda_unusable(_CudaBuild("13.0", devices=1), "cuda") is None
    assert cuda_unusable(_CudaBuild(None), "cpu") is None
    # a ROCm build: torch.version.cuda is None, and its GPUs are "cuda" devices all the same
    assert cuda_unusable(_CudaBuild(None, devices=1, hip="6.4"), "cuda:0") is None
    assert "built for ROCm 6.4" in cuda_unusable(_CudaBuild(None, "No HIP GPUs are available", hip="6.4"), "cuda")


@pytest.mark.parametrize("device", ["gpu", "cuda0", "cuda:", "cuda:-1", "CPU", "xpu0"])
def test_a_device_torch_does_not_know_is_refused_at_settings(device):
    with pytest.raises(ValueError, match=rf"'{device}' is not a torch device: cpu, cuda, cuda:N"):
        DetectorSettings(backend="torch", device=device)


@pytest.mark.parametrize("device", ["cpu", "cpu:0", "cuda", "cuda:1", "xpu", "xpu:0", "mps"])
def test_the_device_names_torch_knows_pass_settings(device):
    assert DetectorSettings(backend="torch", device=device).device == device
