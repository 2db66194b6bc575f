"""Our own FLOP counter: forward hooks on the layers that carry the arithmetic.

Convention (the one Ultralytics reports via thop): FLOPs = 2 x multiply-accumulates of Conv2d
and Linear layers, biases, norms and activations not counted. EMA's two small batched matmuls
are counted through a hook on the EMA module, and the ConvNeXt V2 block's pointwise layers (Linear
parameters applied as 1x1 convs, so no Linear hook fires) through a hook on the block.
"""

from __future__ import annotations

import torch
from torch import nn

from .model.blocks import EMA, ConvNeXtV2Block


def _conv_macs(m: nn.Conv2d, out: torch.Tensor) -> int:
    k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
    return int(out.numel() * k)


def count_flops(model: nn.Module, imgsz: int | tuple[int, int] = 640, batch: int = 1) -> float:
    """FLOPs (not GFLOPs) of one forward pass at ``imgsz`` (square int or (H, W)), eval mode.

    Counts the architecture as built: a fused inference copy (``YOLO.fuse``) is refused, since its
    rewritten blocks do the same work with other layers than the ones counted here.
    """
    if getattr(model, "fused", False):
        raise ValueError("count_flops: this model is fused for inference; count the unfused model")
    h, w = (imgsz, imgsz) if isinstance(imgsz, int) else imgsz
    total = 0

    def conv_hook(m: nn.Module, inp: tuple, out: torch.Tensor) -> None:
        nonlocal total
        total += 2 * _conv_macs(m, out)

    def linear_hook(m: nn.Module, inp: tuple, out: torch.Tensor) -> None:
        nonlocal total
        total += 2 * int(out.numel() * m.in_features)

    def ema_hook(m: EMA, inp: tuple, out: torch.Tensor) -> None:
        nonlocal total
        b, c, hh, ww = inp[0].shape
        # two (1 x Cg) @ (Cg x HW) products per group
        total += 2 * 2 * b * c * hh * ww

    def cx_hook(m: ConvNeXtV2Block, inp: tuple, out: torch.Tensor) -> None:
        nonlocal total
        positions = out.numel() // out.shape[1]  # B * H * W
        for lin in (m.pwconv1, m.pwconv2):
            total += 2 * positions * lin.in_features * lin.out_features

    handles = []
    for mod in model.modules():
        if isinstance(mod, nn.Conv2d):
            handles.append(mod.register_forward_hook(conv_hook))
        elif isinstance(mod, nn.Linear):
            handles.append(mod.register_forward_hook(linear_hook))
        elif isinstance(mod, EMA):
            handles.append(mod.register_forward_hook(ema_hook))
        elif isinstance(mod, ConvNeXtV2Block):
            handles.append(mod.register_forward_hook(cx_hook))
    was_training = model.training
    model.eval()
    try:
        p = next(model.parameters())
        with torch.no_grad():
            model(torch.zeros(batch, 3, h, w, dtype=p.dtype, device=p.device))
    finally:
        for hd in handles:
            hd.remove()
        model.train(was_training)
    return float(total)
