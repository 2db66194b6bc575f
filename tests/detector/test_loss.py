"""Loss pieces against hand-computed values: WIoU v3, CIoU, DFL, the task-aligned assigner."""

import math

import pytest
import torch

from services.detector.loss import (
    DetectionLoss,
    TaskAlignedAssigner,
    WIoUv3,
    bbox2dist,
    ciou,
    dfl_loss,
    pairwise_iou,
)


def test_wiou_v3_by_hand_eval_mode():
    pred = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    target = torch.tensor([[1.0, 1.0, 3.0, 3.0]])
    w = WIoUv3().eval()
    l_iou = 1 - 1 / 7  # inter 1, union 7
    r_wiou = math.exp(2 / 18)  # centre distance^2 = 2, enclosing box 3 x 3
    beta = l_iou / 1.0  # running mean starts at 1
    r = beta / (3.0 * 1.9 ** (beta - 3.0))
    assert w(pred, target).item() == pytest.approx(r * r_wiou * l_iou, rel=1e-5)
    assert w.iou_mean.item() == 1.0  # eval mode does not move the running mean


def test_wiou_v3_running_mean_and_focusing():
    pred = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    target = torch.tensor([[1.0, 1.0, 3.0, 3.0]])
    w = WIoUv3(momentum=0.5).train()
    l_iou = 6 / 7
    out = w(pred, target).item()
    mean = 0.5 * 1.0 + 0.5 * l_iou
    beta = l_iou / mean
    want = beta / (3.0 * 1.9 ** (beta - 3.0)) * math.exp(2 / 18) * l_iou
    assert w.iou_mean.item() == pytest.approx(mean)
    assert out == pytest.approx(want, rel=1e-5)
    # Non-monotonic focusing: r peaks near beta = 1/ln(alpha) and gives outliers (large beta) less weight.
    r = lambda b: b / (3.0 * 1.9 ** (b - 3.0))
    assert r(1 / math.log(1.9)) > r(0.5) and r(1 / math.log(1.9)) > r(6.0)
    assert r(3.0) == pytest.approx(1.0)  # delta: beta = delta gives r = 1


def test_wiou_distance_term_gradient_skips_enclosing_box():
    pred = torch.tensor([[0.0, 0.0, 2.0, 2.0]], requires_grad=True)
    target = torch.tensor([[1.0, 1.0, 3.0, 3.0]])
    WIoUv3().eval()(pred, target).sum().backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


def test_ciou_by_hand():
    a = torch.tensor([0.0, 0.0, 2.0, 2.0])
    b = torch.tensor([1.0, 1.0, 3.0, 3.0])
    # same aspect ratio -> v = 0; CIoU = IoU - rho^2 / c^2
    assert ciou(a, b).item() == pytest.approx(1 / 7 - 2 / 18, abs=1e-6)
    assert ciou(a, a).item() == pytest.approx(1.0, abs=1e-6)


def test_pairwise_iou():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0], [10, 10, 11, 11]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0]])
    assert pairwise_iou(a, b)[:, 0].tolist() == pytest.approx([1 / 7, 0.0], abs=1e-6)


def test_dfl_loss_by_hand():
    logits = torch.zeros(4, 16)  # uniform over 16 bins: CE = ln 16 for any bin
    t = torch.full((1, 4), 2.25)
    assert dfl_loss(logits, t).item() == pytest.approx(math.log(16), rel=1e-6)
    logits = torch.full((4, 16), -100.0)
    logits[:, 2] = 100.0  # all mass on bin 2: target 2.0 costs 0
    assert dfl_loss(logits, torch.full((1, 4), 2.0)).item() == pytest.approx(0.0, abs=1e-4)


def test_bbox2dist_clamps_into_bins():
    d = bbox2dist(torch.tensor([[5.0, 5.0]]), torch.tensor([[0.0, 4.0, 40.0, 6.0]]), 15)
    assert d[0].tolist() == pytest.approx([5.0, 1.0, 14.99, 1.0])


def _toy():
    # 5 anchors (pixels); one gt box, class 0 of 2. Anchor 4 lies outside the gt.
    anc = torch.tensor([[5.0, 5.0], [15.0, 5.0], [25.0, 5.0], [5.0, 15.0], [50.0, 50.0]])
    gt = torch.tensor([[[0.0, 0.0, 30.0, 20.0]]])
    pd_boxes = torch.tensor([[[0.0, 0.0, 30.0, 20.0],  # perfect
                              [2.0, 0.0, 30.0, 20.0],  # close
                              [40.0, 40.0, 60.0, 60.0],  # no overlap
                              [0.0, 0.0, 30.0, 20.0],  # perfect but low score
                              [0.0, 0.0, 30.0, 20.0]]])  # perfect but outside
    scores = torch.tensor([[[0.9, 0.1], [0.8, 0.1], [0.9, 0.1], [0.01, 0.1], [0.9, 0.1]]])
    return anc, gt, pd_boxes, scores


def test_task_aligned_assigner_toy_case():
    anc, gt, pd_boxes, scores = _toy()
    a = TaskAlignedAssigner(topk=2, num_classes=2, alpha=0.5, beta=6.0)
    _, tboxes, tscores, fg, _ = a(scores, pd_boxes, anc, torch.zeros(1, 1, 1), gt, torch.ones(1, 1, 1))
    u1 = ciou(pd_boxes[0, 1], gt[0, 0]).item()
    t0, t1, t3 = 0.9 ** 0.5 * 1.0, 0.8 ** 0.5 * u1 ** 6, 0.01 ** 0.5 * 1.0
    assert t1 > t3  # so top-2 are anchors 0 and 1
    assert fg[0].tolist() == [True, True, False, False, False]
    assert torch.equal(tboxes[0, 0], gt[0, 0])
    # Soft targets: alignment normalised so the best anchor gets the best IoU (1.0).
    assert tscores[0, 0].tolist() == pytest.approx([1.0, 0.0], abs=1e-6)
    assert tscores[0, 1, 0].item() == pytest.approx(t1 / t0 * 1.0, rel=1e-5)
    assert tscores[0, 2:].abs().sum() == 0


def test_assigner_anchor_claimed_by_two_gts_keeps_best_overlap():
    anc = torch.tensor([[10.0, 10.0]])
    gts = torch.tensor([[[0.0, 0.0, 20.0, 20.0], [5.0, 5.0, 40.0, 40.0]]])
    pd = torch.tensor([[[1.0, 1.0, 20.0, 20.0]]])  # overlaps gt 0 far better
    sc = torch.tensor([[[0.5, 0.5]]])
    a = TaskAlignedAssigner(topk=10, num_classes=2)
    labels, _, _, fg, idx = a(sc, pd, anc, torch.tensor([[[0.0], [1.0]]]), gts, torch.ones(1, 2, 1))
    assert fg.tolist() == [[True]] and idx.tolist() == [[0]] and labels.tolist() == [[0]]


def test_assigner_without_gts_is_all_background():
    anc, _, pd_boxes, scores = _toy()
    a = TaskAlignedAssigner(topk=2, num_classes=2)
    _, _, ts, fg, _ = a(scores, pd_boxes, anc, torch.zeros(1, 0, 1), torch.zeros(1, 0, 4), torch.zeros(1, 0, 1))
    assert not fg.any() and ts.sum() == 0


@pytest.mark.parametrize("box", ["ciou", "wiou"])
def test_detection_loss_runs_and_is_finite_with_and_without_targets(box):
    torch.manual_seed(0)
    preds = [torch.randn(2, 64 + 2, s, s, requires_grad=True) for s in (8, 4, 2)]
    crit = DetectionLoss(2, box_loss=box)
    batch = {"cls": torch.tensor([0.0, 1.0]), "bboxes": torch.tensor([[0.5, 0.5, 0.4, 0.4], [0.3, 0.3, 0.2, 0.3]]),
             "batch_idx": torch.tensor([0.0, 1.0])}
    loss, parts = crit(preds, batch)
    loss.backward()
    assert torch.isfinite(loss) and (parts > 0).all()
    empty = {"cls": torch.zeros(0), "bboxes": torch.zeros(0, 4), "batch_idx": torch.zeros(0)}
    loss, parts = crit(preds, empty)
    assert torch.isfinite(loss) and parts[0] == 0 and parts[2] == 0 and parts[1] > 0
    with pytest.raises(ValueError, match="box_loss"):
        DetectionLoss(2, box_loss="giou")
