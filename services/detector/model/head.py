"""Decoupled, anchor-free YOLOv8 detection head with DFL box regression."""

from __future__ import annotations

import math

import torch
from torch import nn

from .blocks import DFL, Conv


def make_anchors(feats: list[torch.Tensor], strides: tuple[int, ...], offset: float = 0.5
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor centres in grid units (A, 2) and their strides (A, 1) for the given feature maps."""
    points, stride_t = [], []
    for f, s in zip(feats, strides):
        h, w = f.shape[2:]
        sx = torch.arange(w, device=f.device, dtype=f.dtype) + offset
        sy = torch.arange(h, device=f.device, dtype=f.dtype) + offset
        yy, xx = torch.meshgrid(sy, sx, indexing="ij")
        points.append(torch.stack((xx, yy), -1).view(-1, 2))
        stride_t.append(torch.full((h * w, 1), float(s), device=f.device, dtype=f.dtype))
    return torch.cat(points), torch.cat(stride_t)


def dist2bbox(distance: torch.Tensor, anchor_points: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """(left, top, right, bottom) distances from anchor points -> xyxy boxes."""
    lt, rb = distance.chunk(2, dim)
    return torch.cat((anchor_points - lt, anchor_points + rb), dim)


class Detect(nn.Module):
    """YOLOv8 Detect head: per level a box branch (4 x reg_max logits) and a class branch.

    ``forward`` returns the raw per-level maps (B, 4*reg_max + nc, H, W) in training mode, and in
    eval mode the decoded tensor (B, 4 + nc, A): xywh in input pixels, then class probabilities.
    """

    def __init__(self, nc: int, ch: tuple[int, ...], strides: tuple[int, ...] = (8, 16, 32),
                 reg_max: int = 16) -> None:
        super().__init__()
        self.nc = nc
        self.nl = len(ch)
        self.reg_max = reg_max
        self.no = nc + 4 * reg_max
        self.strides = tuple(strides)
        c2 = max(16, ch[0] // 4, reg_max * 4)
        c3 = max(ch[0], min(nc, 100))
        self.cv2 = nn.ModuleList(
            nn.Sequential(Conv(x, c2, 3), Conv(c2, c2, 3), nn.Conv2d(c2, 4 * reg_max, 1)) for x in ch)
        self.cv3 = nn.ModuleList(
            nn.Sequential(Conv(x, c3, 3), Conv(c3, c3, 3), nn.Conv2d(c3, nc, 1)) for x in ch)
        self.dfl = DFL(reg_max)

    def bias_init(self, imgsz: int = 640) -> None:
        """Ultralytics' prior: box logits 1.0; class logit log(5 / nc / cells), i.e. ~5 objects per image."""
        for a, b, s in zip(self.cv2, self.cv3, self.strides):
            a[-1].bias.data[:] = 1.0
            b[-1].bias.data[: self.nc] = math.log(5 / self.nc / (imgsz / s) ** 2)

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor] | torch.Tensor:
        out = [torch.cat((self.cv2[i](x), self.cv3[i](x)), 1) for i, x in enumerate(xs)]
        if self.training:
            return out
        return self.decode(out)

    def decode(self, out: list[torch.Tensor]) -> torch.Tensor:
        """Raw level maps -> (B, 4 + nc, A): boxes xywh in input pixels, sigmoid class scores."""
        b = out[0].shape[0]
        anchors, stride_t = make_anchors(out, self.strides)
        x = torch.cat([o.reshape(b, self.no, -1) for o in out], 2)
        box, cls = x.split((4 * self.reg_max, self.nc), 1)
        xyxy = dist2bbox(self.dfl(box), anchors.T.unsqueeze(0), dim=1)
        xy = (xyxy[:, :2] + xyxy[:, 2:]) / 2
        wh = xyxy[:, 2:] - xyxy[:, :2]
        return torch.cat((torch.cat((xy, wh), 1) * stride_t.T, cls.sigmoid()), 1)
