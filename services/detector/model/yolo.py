"""YOLOv8 (n by default) and SCEW-YOLOv8, assembled from a small config.

The graph is YOLOv8's (``ultralytics/cfg/models/v8/yolov8.yaml``), with each layer given a name.
``ModelConfig`` says which strided convs become SPD-Conv, which C2f become C2f-CX and after which
layers EMA attention sits; ``scew_config`` fills in our chosen placements from four on/off
switches, so every group of the paper's ablation is one call.

Layer index (Ultralytics) -> name:
    0 stem, 1 down1, 2 c2f1, 3 down2, 4 c2f2 (P3), 5 down3, 6 c2f3 (P4), 7 down4, 8 c2f4, 9 sppf (P5),
    12 td_p4, 15 td_p3 (out P3), 16 pan_down3, 18 pan_p4 (out P4), 19 pan_down4, 21 pan_p5 (out P5),
    22 head.
"""

from __future__ import annotations

import math
from copy import deepcopy

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import DFL, EMA, SPPF, C2f, Conv, ConvNeXtV2Block, SPDConv
from .config import (  # noqa: F401  (the config lives without torch; re-exported here)
    C2FS,
    EMA_SITES,
    SCEW_CX,
    SCEW_EMA,
    SCEW_SPD,
    STRIDED,
    ModelConfig,
    ablation_config,
    scew_config,
    yolov8n_config,
)
from .head import Detect


def _ch(c: int, cfg: ModelConfig) -> int:
    return int(math.ceil(min(c, cfg.max_channels) * cfg.width / 8) * 8)


def _n(n: int, cfg: ModelConfig) -> int:
    return max(round(n * cfg.depth), 1)


class YOLO(nn.Module):
    """YOLOv8 backbone + PAN neck + Detect head, with SCEW modules where the config says.

    Input (B, 3, H, W) in [0, 1], H and W multiples of 32. Output: see ``Detect.forward``.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = {k: _ch(v, cfg) for k, v in {"c64": 64, "c128": 128, "c256": 256, "c512": 512, "c1024": 1024}.items()}

        def down(name: str, c1: int, c2: int) -> nn.Module:
            return SPDConv(c1, c2, cfg.spd_kernel) if name in cfg.spd else Conv(c1, c2, 3, 2)

        def c2f(name: str, c1: int, c2: int, n: int, shortcut: bool) -> nn.Module:
            return C2f(c1, c2, _n(n, cfg), shortcut, cx=name in cfg.cx)

        c16, c32, c64, c128, c256 = c["c64"], c["c128"], c["c256"], c["c512"], c["c1024"]
        # Backbone
        self.stem = down("stem", 3, c16)  # 3 -> 16, /2
        self.down1 = down("down1", c16, c32)  # /4
        self.c2f1 = c2f("c2f1", c32, c32, 3, True)
        self.down2 = down("down2", c32, c64)  # /8
        self.c2f2 = c2f("c2f2", c64, c64, 6, True)  # P3
        self.down3 = down("down3", c64, c128)  # /16
        self.c2f3 = c2f("c2f3", c128, c128, 6, True)  # P4
        self.down4 = down("down4", c128, c256)  # /32
        self.c2f4 = c2f("c2f4", c256, c256, 3, True)
        self.sppf = SPPF(c256, c256, 5)  # P5
        # PAN neck: top-down then bottom-up
        self.td_p4 = c2f("td_p4", c256 + c128, c128, 3, False)  # /16
        self.td_p3 = c2f("td_p3", c128 + c64, c64, 3, False)  # /8, out P3
        self.pan_down3 = down("pan_down3", c64, c64)
        self.pan_p4 = c2f("pan_p4", c64 + c128, c128, 3, False)  # /16, out P4
        self.pan_down4 = down("pan_down4", c128, c128)
        self.pan_p5 = c2f("pan_p5", c128 + c256, c256, 3, False)  # /32, out P5
        chans = {"c2f1": c32, "c2f2": c64, "c2f3": c128, "c2f4": c256, "sppf": c256, "td_p4": c128,
                 "td_p3": c64, "pan_p4": c128, "pan_p5": c256}
        self.ema = nn.ModuleDict({k: EMA(chans[k], cfg.ema_groups) for k in cfg.ema})
        self.head = Detect(cfg.nc, (c64, c128, c256), (8, 16, 32), cfg.reg_max)
        self.head.bias_init(640)

    fused: bool = False

    def fuse(self) -> YOLO:
        """An inference-only copy with the same outputs (to float rounding) and fewer passes over memory.

        Every Conv's BatchNorm is folded into its conv weights, ConvNeXt V2 blocks, EMA and DFL
        become their eval-time rewrites (``ConvNeXtV2Block.fuse``, ``EMA.fuse``, ``DFL.fuse``), and
        the copy keeps its 4D weights and activations in channels-last memory (oneDNN's fast layout;
        in one 2-thread run at 640 it took 27-28 % off both BN-folded models). ``self`` is untouched, so training and
        checkpoints keep the original modules; the copy refuses ``train()``. Parameter count and
        FLOPs are those of ``self``: count them there.
        """
        if self.fused:
            return self
        device = next(self.parameters()).device
        m = deepcopy(self).cpu().eval()  # rewrites build their buffers on the CPU
        m.requires_grad_(False)
        for parent in list(m.modules()):
            for name, child in parent.named_children():
                if isinstance(child, Conv):
                    child.fuse()
                elif isinstance(child, (ConvNeXtV2Block, EMA, DFL)):
                    setattr(parent, name, child.fuse())
        m.fused = True
        return m.to(device=device, memory_format=torch.channels_last)

    def train(self, mode: bool = True) -> YOLO:
        """As ``nn.Module.train``; a fused model (folded BatchNorm, no GRN/LayerNorm params) cannot train."""
        if mode and self.fused:
            raise RuntimeError("this YOLO was fused for inference (YOLO.fuse); train the unfused model")
        return super().train(mode)

    def _a(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """Apply EMA after layer ``name`` if the config puts one there."""
        return self.ema[name](x) if name in self.ema else x

    def forward(self, x: torch.Tensor) -> list[torch.Tensor] | torch.Tensor:
        a = self._a
        if self.fused:  # NHWC memory end to end: oneDNN's convs and the rewritten blocks' fast layout
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.down1(self.stem(x))
        x = a("c2f1", self.c2f1(x))
        p3 = a("c2f2", self.c2f2(self.down2(x)))
        p4 = a("c2f3", self.c2f3(self.down3(p3)))
        p5 = a("sppf", self.sppf(a("c2f4", self.c2f4(self.down4(p4)))))
        t4 = a("td_p4", self.td_p4(torch.cat((F.interpolate(p5, scale_factor=2.0, mode="nearest"), p4), 1)))
        o3 = a("td_p3", self.td_p3(torch.cat((F.interpolate(t4, scale_factor=2.0, mode="nearest"), p3), 1)))
        o4 = a("pan_p4", self.pan_p4(torch.cat((self.pan_down3(o3), t4), 1)))
        o5 = a("pan_p5", self.pan_p5(torch.cat((self.pan_down4(o4), p5), 1)))
        return self.head([o3, o4, o5])


def build_model(cfg: ModelConfig) -> YOLO:
    """Build a freshly initialised model from its config."""
    return YOLO(cfg)


def count_params(model: nn.Module) -> int:
    """All parameters, trainable or not (the DFL weights count, as in Ultralytics' summary)."""
    return sum(p.numel() for p in model.parameters())


# Ultralytics layer index -> our attribute path.
_ULTRA_INDEX = {
    0: "stem", 1: "down1", 2: "c2f1", 3: "down2", 4: "c2f2", 5: "down3", 6: "c2f3", 7: "down4",
    8: "c2f4", 9: "sppf", 12: "td_p4", 15: "td_p3", 16: "pan_down3", 18: "pan_p4", 19: "pan_down4",
    21: "pan_p5", 22: "head",
}


class WeightMappingError(ValueError):
    """A foreign state dict does not fit our model; names the key and why."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


def map_ultralytics_state_dict(sd: dict[str, torch.Tensor], model: YOLO) -> dict[str, torch.Tensor]:
    """Rename an Ultralytics YOLOv8 state dict (``model.<i>.<rest>``) to ours and check every shape.

    Accepts keys with or without the leading ``model.``. Raises ``WeightMappingError`` for a key
    with no counterpart, a shape mismatch, or one of our tensors left unfilled. Load the result
    with ``model.load_state_dict(mapped)``.
    """
    ours = model.state_dict()
    out: dict[str, torch.Tensor] = {}
    for key, value in sd.items():
        k = key.removeprefix("model.")
        idx, _, rest = k.partition(".")
        if not idx.isdigit() or int(idx) not in _ULTRA_INDEX:
            raise WeightMappingError(key, "not a YOLOv8 layer index we know")
        name = f"{_ULTRA_INDEX[int(idx)]}.{rest}"
        if name not in ours:
            raise WeightMappingError(key, f"maps to {name}, which this model does not have")
        if tuple(ours[name].shape) != tuple(value.shape):
            raise WeightMappingError(key, f"shape {tuple(value.shape)} != ours {tuple(ours[name].shape)}")
        out[name] = value
    missing = sorted(set(ours) - set(out))
    if missing:
        raise WeightMappingError(missing[0], f"not provided ({len(missing)} of our tensors missing)")
    return out
