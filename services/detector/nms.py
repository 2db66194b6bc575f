"""Vectorised non-maximum suppression of our own, and the post-processing of raw model output.

NumPy only: the ONNX detector runs without importing torch (1.9 s and ~200 MiB less at every start
of the service); torch callers hand their tensors over as they are (``postprocess`` takes either).
"""

from __future__ import annotations

import numpy as np


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (N, M) of xyxy boxes a (N, 4) and b (M, 4); 0 where both are empty."""
    inter_wh = np.clip(np.minimum(a[:, None, 2:], b[None, :, 2:]) - np.maximum(a[:, None, :2], b[None, :, :2]), 0, None)
    inter = inter_wh[..., 0] * inter_wh[..., 1]
    area = lambda x: np.clip(x[:, 2] - x[:, 0], 0, None) * np.clip(x[:, 3] - x[:, 1], 0, None)
    union = area(a)[:, None] + area(b)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


NMS_BLOCK = 64  # boxes settled together; bounds the work of a long suppression chain


def nms(boxes: np.ndarray, scores: np.ndarray, iou_thres: float) -> np.ndarray:
    """Greedy NMS, exact, without a Python loop over boxes.

    Boxes are sorted by score; box i survives iff no surviving higher-scored box overlaps it by
    more than ``iou_thres``. The sorted boxes are settled in blocks of ``NMS_BLOCK``: a block's
    boxes that a box kept in an earlier block overlaps go first (one IoU matrix against the kept
    ones), then the rest of the block is found as a fixed point of matrix-vector steps on its own
    upper-triangular overlap matrix. Each step settles at least one more box, so a chain of
    suppressions costs at most a block's length of steps on a block-sized matrix: O(N^2) in all
    instead of O(N^3) for one fixed point over every box (3,000 boxes in one chain: seconds).
    Returns kept indices, best first.
    """
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(-scores, kind="stable")
    b = boxes[order]
    keep = np.zeros(len(b), bool)
    for start in range(0, len(b), NMS_BLOCK):  # a loop over blocks (one for a usual frame)
        blk = b[start:start + NMS_BLOCK]
        alive = np.ones(len(blk), bool)
        kept = np.flatnonzero(keep[:start])
        if kept.size:
            alive = ~(box_iou(b[kept], blk) > iou_thres).any(0)
        over = np.triu(box_iou(blk, blk) > iou_thres, k=1) & alive[:, None]  # over[j, i]: j beats i
        k = alive
        while True:
            # A box is suppressed iff some kept, higher-scored box overlaps it.
            new = alive & ~(over & k[:, None]).any(0)
            if np.array_equal(new, k):
                break
            k = new
        keep[start:start + len(blk)] = k
    return order[keep]


def batched_nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_thres: float) -> np.ndarray:
    """Per-class NMS in one pass: boxes of different classes are shifted apart so they never overlap."""
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    # the span of all coordinates (not the largest one: boxes partly off the image are negative)
    offset = classes.astype(boxes.dtype)[:, None] * (boxes.max() - boxes.min() + 1)
    return nms(boxes + offset, scores, iou_thres)


def postprocess(pred, conf_thres: float = 0.25, iou_thres: float = 0.7, max_det: int = 300,
                max_candidates: int = 3000) -> list[np.ndarray]:
    """Decoded model output (B, 4 + nc, A), an array or a torch tensor (any device) -> per image an
    (N, 6) float32 array [x1, y1, x2, y2, score, class].

    One label per box (the best class), as YOLOv8 does at inference.
    """
    if hasattr(pred, "detach"):  # a torch tensor: to the host, without importing torch here
        pred = pred.detach().cpu().numpy()
    pred = np.asarray(pred, np.float32)
    out = []
    nc = pred.shape[1] - 4
    for p in pred.transpose(0, 2, 1):  # (A, 4 + nc); a loop over images, not boxes
        cls = p[:, 4:4 + nc].argmax(1)
        score = p[np.arange(len(p)), 4 + cls]
        # a box with a NaN or inf coordinate (a model gone wrong) is no box: one would make the
        # class offset of batched_nms NaN, every IoU NaN, and nothing suppressed in the image
        sel = (score > conf_thres) & np.isfinite(p[:, :4]).all(1)
        p, score, cls = p[sel], score[sel], cls[sel]
        if len(score) > max_candidates:
            top = np.argsort(-score, kind="stable")[:max_candidates]
            p, score, cls = p[top], score[top], cls[top]
        xy, wh = p[:, :2], p[:, 2:4]
        boxes = np.concatenate((xy - wh / 2, xy + wh / 2), 1)
        keep = batched_nms(boxes, score, cls, iou_thres)[:max_det]
        out.append(np.concatenate((boxes[keep], score[keep, None], cls[keep, None].astype(np.float32)), 1))
    return out
