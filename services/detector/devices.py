"""Torch device names: which the detector takes, and why a CUDA one cannot run in this process.

Used by the service's settings and model load and by the training CLI; torch is passed in (or
imported only for a CUDA name), so checking a name costs nothing.
"""

from __future__ import annotations

import argparse
import re

_NAME = re.compile(r"(cpu|cuda|xpu|mps)(:\d+)?")
# The oldest Linux driver each CUDA major runs on (NVIDIA's minor version compatibility).
_DRIVER_FOR_CUDA = {12: "525.60", 13: "580.65"}


def check_device_name(device: str) -> str:
    """``device`` if torch knows its form, else ValueError saying which forms there are."""
    if not _NAME.fullmatch(device):
        raise ValueError(f"{device!r} is not a torch device: cpu, cuda, cuda:N (the GPU's index), xpu[:N] or mps")
    return device


def cuda_unusable(torch, device: str) -> str | None:
    """Why ``device`` (``cuda``, ``cuda:N``) cannot run in this process, in words that point at
    the fix; None if it can, or if ``device`` is not a CUDA one."""
    if not device.startswith("cuda"):
        return None
    if torch.version.cuda is None and getattr(torch.version, "hip", None) is None:  # ROCm serves "cuda" too
        return ("this torch is a CPU-only build: install a CUDA one (for the image: the gpu profile's "
                "cabbage-perception:gpu, deploy/Dockerfile with TORCH_VARIANT=cuda)")
    if not torch.cuda.is_available():
        try:  # torch's own reason: no driver, or one too old for the CUDA this torch was built for
            torch.cuda.init()
            reason = "no CUDA device is visible to this process"
        except (RuntimeError, AssertionError) as exc:  # AssertionError: "Torch not compiled with CUDA", on some
            reason = str(exc).split(". ")[0].rstrip(".") or type(exc).__name__
        if torch.version.cuda is None:  # a ROCm build
            return f"{reason} (this torch is built for ROCm {torch.version.hip}; `rocm-smi` on the host shows the GPU)"
        major = int(torch.version.cuda.split(".")[0])
        need = f", which needs NVIDIA driver {_DRIVER_FOR_CUDA[major]} or newer" if major in _DRIVER_FOR_CUDA else ""
        return (f"{reason} (this torch is built for CUDA {torch.version.cuda}{need}; in a container, the "
                "engine needs the NVIDIA Container Toolkit and the container a GPU: compose's detector-gpu "
                "reserves one, `docker run --gpus all`; `nvidia-smi` on the host shows the driver)")
    index = device.partition(":")[2]
    count = torch.cuda.device_count()
    if index and int(index) >= count:
        return ("this process sees one CUDA device, cuda:0" if count == 1
                else f"this process sees {count} CUDA devices, cuda:0 to cuda:{count - 1}")
    return None


def device_arg(text: str) -> str:
    """argparse ``type`` of a ``--device``: a torch device this process can run on."""
    try:
        check_device_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if text.startswith("cuda"):
        import torch

        why = cuda_unusable(torch, text)
        if why:
            raise argparse.ArgumentTypeError(f"{text}: {why}; or --device cpu")
    return text
