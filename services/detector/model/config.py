"""What a model is, without torch: the config every checkpoint and ONNX export carries, and the
SCEW placements. The ONNX detector reads it from the export's metadata and never imports torch."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator

STRIDED = ("stem", "down1", "down2", "down3", "down4", "pan_down3", "pan_down4")
C2FS = ("c2f1", "c2f2", "c2f3", "c2f4", "td_p4", "td_p3", "pan_p4", "pan_p5")
EMA_SITES = C2FS + ("sppf",)

# Our SCEW placements (reasoning in services/detector/README.md; figures from `cabbage bench
# detector --flops-only`). Each strided 3x3 conv of YOLOv8n costs the same FLOPs at every stage
# (channels double as the map halves), and SPD-Conv multiplies it by 4: +0.71 GFLOPs wherever it
# goes. Only at the P4->P5 downsample does it also add the ~0.8 M parameters the paper's 3.8 M
# implies (earlier stages add 1-221 k). C2f-CX in the P3 and P4 backbone stages (7x7 depthwise
# context at the scales where the crop's leaves overlap) gives back 0.46 GFLOPs, and EMA on the
# three neck outputs re-weights each scale right before the head. One class, 640: 3.82 M, 8.51 GFLOPs.
SCEW_SPD = ("down4",)
SCEW_CX = ("c2f2", "c2f3")
SCEW_EMA = ("td_p3", "pan_p4", "pan_p5")


class ModelConfig(BaseModel):
    """Everything needed to rebuild a model; stored in every checkpoint."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = "yolov8n"
    nc: int = 1
    names: tuple[str, ...] = ()
    width: float = 0.25
    depth: float = 0.33
    max_channels: int = 1024
    reg_max: int = 16
    spd: tuple[str, ...] = ()
    spd_kernel: int = 3
    cx: tuple[str, ...] = ()
    ema: tuple[str, ...] = ()
    ema_groups: int = 8
    box_loss: Literal["ciou", "wiou"] = "ciou"

    @field_validator("spd", "cx", "ema")
    @classmethod
    def _check_sites(cls, v: tuple[str, ...], info: ValidationInfo) -> tuple[str, ...]:
        allowed, what = {"spd": (STRIDED, "strided conv(s)"), "cx": (C2FS, "C2f(s)"),
                         "ema": (EMA_SITES, "site(s)")}[info.field_name]
        bad = set(v) - set(allowed)
        if bad:
            raise ValueError(f"{info.field_name}: unknown {what} {sorted(bad)}; choose from {allowed}")
        return v


def yolov8n_config(nc: int = 1, names: tuple[str, ...] = ()) -> ModelConfig:
    """Plain YOLOv8n."""
    return ModelConfig(name="yolov8n", nc=nc, names=names)


def scew_config(nc: int = 1, names: tuple[str, ...] = (), spd: bool = True, cx: bool = True,
                ema: bool = True, wiou: bool = True) -> ModelConfig:
    """SCEW-YOLOv8 with each of its four improvements switched on or off (the ablation groups)."""
    flags = "".join(c for c, on in zip("SCEW", (spd, cx, ema, wiou)) if on)
    return ModelConfig(
        name="scew-yolov8" if flags == "SCEW" else (f"yolov8n-{flags}" if flags else "yolov8n"),
        nc=nc, names=names,
        spd=SCEW_SPD if spd else (), cx=SCEW_CX if cx else (), ema=SCEW_EMA if ema else (),
        box_loss="wiou" if wiou else "ciou")


def ablation_config(group: int, nc: int = 1, names: tuple[str, ...] = ()) -> ModelConfig:
    """Config of group 1..16 of the paper's ablation (../shared/reference/ablation.csv order)."""
    table = {
        1: "", 2: "S", 3: "C", 4: "E", 5: "W", 6: "SC", 7: "SE", 8: "SW", 9: "CE", 10: "CW", 11: "EW",
        12: "SCE", 13: "SCW", 14: "SEW", 15: "CEW", 16: "SCEW",
    }
    if group not in table:
        raise ValueError(f"ablation group {group} does not exist (1..16)")
    f = table[group]
    return scew_config(nc, names, spd="S" in f, cx="C" in f, ema="E" in f, wiou="W" in f)
