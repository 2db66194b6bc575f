"""Vectorised non-maximum suppression of our own, and the post-processing of raw model output."""

from __future__ import annotations

import torch

from .loss import pairwise_iou


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_thres: float) -> torch.Tensor:
    """Greedy NMS, exact, without a Python loop over boxes.

    Boxes are sorted by score; box i survives iff no surviving higher-scored box overlaps it by
    more than ``iou_thres``. That fixed point is found by repeated matrix-vector steps on the
    upper-triangular overlap matrix; each step settles at least one more box, and in practice a
    handful of steps settle all (suppression chains are short). Returns kept indices, best first.
    """
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = scores.argsort(descending=True)
    b = boxes[order]
    over = torch.triu(pairwise_iou(b, b) > iou_thres, diagonal=1)  # over[j, i]: j beats i
    keep = torch.ones(len(b), dtype=torch.bool, device=b.device)
    while True:
        # A box is suppressed iff some kept, higher-scored box overlaps it.
        new = ~(over & keep[:, None]).any(0)
        if torch.equal(new, keep):
            break
        keep = new
    return order[keep]


def batched_nms(boxes: torch.Tensor, scores: torch.Tensor, classes: torch.Tensor, iou_thres: float
                ) -> torch.Tensor:
    """Per-class NMS in one pass: boxes of different classes are shifted apart so they never overlap."""
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    # the span of all coordinates (not the largest one: boxes partly off the image are negative)
    offset = classes.to(boxes.dtype)[:, None] * (boxes.max() - boxes.min() + 1)
    return nms(boxes + offset, scores, iou_thres)


def postprocess(pred: torch.Tensor, conf_thres: float = 0.25, iou_thres: float = 0.7, max_det: int = 300,
                max_candidates: int = 3000) -> list[torch.Tensor]:
    """Decoded model output (B, 4 + nc, A) -> per image a (N, 6) tensor [x1, y1, x2, y2, score, class].

    One label per box (the best class), as YOLOv8 does at inference.
    """
    out = []
    nc = pred.shape[1] - 4
    for p in pred.transpose(1, 2):  # (A, 4 + nc); a loop over images, not boxes
        score, cls = p[:, 4:4 + nc].max(1)
        sel = score > conf_thres
        p, score, cls = p[sel], score[sel], cls[sel]
        if score.numel() > max_candidates:
            top = score.topk(max_candidates).indices
            p, score, cls = p[top], score[top], cls[top]
        xy, wh = p[:, :2], p[:, 2:4]
        boxes = torch.cat((xy - wh / 2, xy + wh / 2), 1)
        keep = batched_nms(boxes, score, cls, iou_thres)[:max_det]
        out.append(torch.cat((boxes[keep], score[keep, None], cls[keep, None].to(boxes.dtype)), 1))
    return out
