"""ONNX export parity, dynamic batch, and the shared predict() interface of both backends."""

import numpy as np
import pytest
import torch

from services.detector.backends import (
    BackendError,
    OnnxBackend,
    TorchBackend,
    finish,
    load_backend,
    preprocess,
)
from services.detector.export import ExportError, check_parity, export_onnx
from services.detector.model.yolo import build_model, scew_config, yolov8n_config


def _randomised(cfg):
    """A model with non-trivial BatchNorm statistics and GRN gains, so parity means something."""
    torch.manual_seed(0)
    m = build_model(cfg).eval()
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.1, 0.1)
            mod.running_var.uniform_(0.5, 1.5)
    for n, p in m.named_parameters():
        if n.endswith(("grn.gamma", "grn.beta")):
            p.data.uniform_(-0.5, 0.5)
    return m


@pytest.mark.parametrize("fuse", [True, False], ids=["fused", "unfused"])
@pytest.mark.parametrize("cfg", [yolov8n_config(2), scew_config(2)], ids=["yolov8n", "scew"])
def test_onnx_parity_and_dynamic_batch(cfg, fuse, tmp_path):
    """Both export forms against the unfused torch model (check_parity runs the model as given)."""
    import onnx

    m = _randomised(cfg)
    path = export_onnx(m, tmp_path / "m.onnx", imgsz=128, fuse=fuse)
    proto = onnx.load(str(path))
    assert proto.opset_import[0].version >= 17
    assert proto.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"
    diff = check_parity(m, path, imgsz=128, batch=3)
    assert diff["scores"] <= 1e-4 and diff["boxes"] <= 1e-4


def test_export_refuses_old_opset(tmp_path):
    with pytest.raises(ExportError, match="opset 13"):
        export_onnx(build_model(yolov8n_config(1)), tmp_path / "m.onnx", 64, opset=13)


def test_preprocess_letterboxes_and_finish_maps_back_to_original_pixels():
    img = np.zeros((50, 100, 3), np.uint8)
    img[:, :, 2] = 255  # red in BGR
    x, meta = preprocess([img], 64)
    assert x.shape == (1, 3, 64, 64) and x.dtype == np.float32
    assert meta[0].tolist() == pytest.approx([0.64, 0.64, 0.0, 16.0])
    assert x[0, 0, 32, 32] == pytest.approx(1.0) and x[0, 2, 32, 32] == 0.0  # RGB order
    assert x[0, 0, 0, 0] == pytest.approx(114 / 255)
    # One box at letterbox xywh (32, 32, 12.8, 6.4) = xyxy (25.6, 28.8)-(38.4, 35.2) -> original (40, 20)-(60, 30).
    pred = torch.zeros(1, 5, 1)
    pred[0, :, 0] = torch.tensor([32.0, 32.0, 12.8, 6.4, 0.9])
    p = finish(pred, meta, [(50, 100)], conf=0.25, iou=0.7, max_det=300)[0]
    assert p.boxes[0].tolist() == pytest.approx([40.0, 20.0, 60.0, 30.0], abs=1e-4)
    assert p.classes.tolist() == [0] and p.scores[0] == pytest.approx(0.9)


@pytest.mark.parametrize("h, w, imgsz", [(1240, 1624, 320), (1024, 1224, 640), (501, 1001, 640), (7, 3000, 640)])
def test_a_box_over_the_whole_resized_image_maps_back_to_the_whole_image(h, w, imgsz):
    """Where the ratio does not divide the size, the resize rounds each axis on its own: one ratio for
    both left the short axis up to 0.5 / r px off (1624 x 1240 at 320: a box to the bottom edge
    ended 1.7 px above it). Training scales labels per axis too."""
    _, meta = preprocess([np.zeros((h, w, 3), np.uint8)], imgsz)
    rx, ry, left, top = meta[0]
    nw, nh = round(w * rx), round(h * ry)
    pred = torch.zeros(1, 5, 1)
    pred[0, :, 0] = torch.tensor([left + nw / 2, top + nh / 2, nw, nh, 0.9], dtype=torch.float64)
    p = finish(pred, meta, [(h, w)], conf=0.25, iou=0.7, max_det=300)[0]
    assert p.boxes[0].tolist() == pytest.approx([0, 0, w, h], abs=1e-2)


def test_a_box_in_the_letterbox_padding_is_not_a_detection():
    _, meta = preprocess([np.zeros((1240, 1624, 3), np.uint8)], 320)
    pred = torch.zeros(1, 5, 2)
    pred[0, :, 0] = torch.tensor([160.0, 10.0, 40.0, 10.0, 0.9])  # in the top padding (rows 0-37)
    pred[0, :, 1] = torch.tensor([160.0, 160.0, 40.0, 40.0, 0.8])
    p = finish(pred, meta, [(1240, 1624)], conf=0.25, iou=0.7, max_det=300)[0]
    assert len(p.boxes) == 1 and p.scores[0] == pytest.approx(0.8)


def test_torch_and_onnx_backends_agree(tmp_path):
    m = _randomised(yolov8n_config(2))
    with torch.no_grad():  # push some scores over the threshold so there is something to compare
        for seq in m.head.cv3:
            seq[-1].bias.fill_(0.0)
    path = export_onnx(m, tmp_path / "m.onnx", imgsz=128)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (90, 120, 3), dtype=np.uint8), rng.integers(0, 255, (128, 64), dtype=np.uint8)]
    tb, ob = TorchBackend(m, imgsz=128, conf=0.3), OnnxBackend(path, conf=0.3)
    x, _ = preprocess(images, 128)
    raw_t, raw_o = tb._forward(x), ob._forward(x)
    assert (raw_t[:, 4:] - raw_o[:, 4:]).abs().max() <= 1e-4
    assert (raw_t[:, :4] - raw_o[:, :4]).abs().max() / 128 <= 1e-4
    a, b = tb.predict(images), ob.predict(images)
    for pa, pb, (h, w) in zip(a, b, [(90, 120), (128, 64)]):
        assert len(pa.scores) > 5 and len(pb.scores) > 5
        # Both go through the same finish(); a random net has many near-tied boxes, so NMS may
        # keep a different one of a tie: counts agree closely, not exactly.
        assert abs(len(pa.scores) - len(pb.scores)) <= max(2, len(pa.scores) // 10)
        assert (pa.boxes[:, [0, 2]] <= w).all() and (pa.boxes[:, [1, 3]] <= h).all()
    with pytest.raises(BackendError, match="image 0"):
        TorchBackend(m, imgsz=128).predict([np.zeros((0, 0, 3), np.uint8)])
    # a float image in [0, 1] would become all zeros in the uint8 batch, uint16 wrap modulo 256,
    # one channel fail to broadcast: each is refused by name instead
    for bad in (np.full((8, 8, 3), 0.8, np.float32), np.full((8, 8, 3), 40000, np.uint16), np.zeros((8, 8, 1), np.uint8)):
        with pytest.raises(BackendError, match=r"image 1: expected .* uint8 array"):
            TorchBackend(m, imgsz=128).predict([images[0], bad])
    with pytest.raises(BackendError, match="no such file"):
        load_backend(tmp_path / "missing.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"garbage")
    with pytest.raises(BackendError, match="bad.onnx: ONNX Runtime cannot load it"):
        OnnxBackend(tmp_path / "bad.onnx")


def test_export_leaves_the_callers_model_as_it_was(tmp_path):
    """Exporting (fused or not) works on a copy: the model keeps its training mode."""
    from services.detector.export import export_onnx
    from services.detector.model.yolo import build_model, yolov8n_config

    model = build_model(yolov8n_config(nc=1)).train()
    for fuse in (True, False):
        export_onnx(model, tmp_path / f"m{fuse}.onnx", imgsz=64, fuse=fuse)
        assert model.training
