"""The detector service: its logic on the fake bus with a real (untrained) model, start-up refusals
of the real process, and the real process over real Zenoh on a simulator frame with the shipped weights."""

import signal
import subprocess
import sys
import threading
import time
from collections import Counter

import numpy as np
import pytest

from services.detector.service import DEFAULT_WEIGHTS, DetectorSettings, load_model, main
from shared import keys
from shared.bus import ZenohBus
from shared.fakebus import FakeBus
from shared.schemas import Detections, Header, Image, PointCloud, Status, SyncedFrame
from shared.service import Service, wait_for
from shared.testing import REPO, free_port, peer_env, peer_settings, spawn

MS = 1_000_000
T0 = 1_765_000_000 * 1_000_000_000


def synced(fid, bgr=None, data=None, w=96, h=64):
    """A SyncedFrame with a JPEG image (``data`` replaces its bytes) and an empty cloud."""
    stamp = T0 + fid * 100 * MS
    bgr = np.random.default_rng(fid).integers(0, 255, (h, w, 3), dtype=np.uint8) if bgr is None else bgr
    img = Image.from_bgr(bgr, Header(stamp_ns=stamp, frame_id="camera", seq=fid))
    if data is not None:
        img = Image(header=img.header, encoding="jpeg", width=img.width, height=img.height, data=data)
    return SyncedFrame(header=Header(stamp_ns=stamp, frame_id="camera", seq=fid, sync_id=fid), image=img,
                       cloud=PointCloud.empty(Header(stamp_ns=stamp, frame_id="livox")), interval_ns=0)


def fake_service(ckpt, **kw):
    st = DetectorSettings(robot="r1", cam="c0", backend="torch", weights=str(ckpt), imgsz=64, join_grace_ms=0,
                          poll_ms=20, **kw)
    bus = FakeBus()
    svc = Service("detector", st, bus)
    main(svc)
    return bus, svc


def test_fake_bus_detections_for_the_frame_id_in_original_pixels_and_corrupt_images_counted(tiny_ckpt):
    bus, svc = fake_service(tiny_ckpt, conf=0.0005, max_det=7)
    key_f, key_d = keys.frame("r1", "c0"), keys.detections("r1", "c0")
    try:
        for fid in (1, 2, 3):
            data = b"\xff\xd8 not really a jpeg" if fid == 2 else None
            bus.put(key_f, synced(fid, w=200, h=100, data=data))
            assert wait_for(lambda n=fid: svc.stats.get("frames.detected") + svc.stats.get("frames.corrupt") == n, 10)
        out = bus.published[key_d]
        assert [d.header.sync_id for d in out] == [1, 3]
        for d in out:
            assert isinstance(d, Detections) and (d.width, d.height) == (200, 100)
            assert 0 < len(d) <= 7 and d.class_names == ["cabbage"] and d.instance == "0"
            assert np.all(d.boxes[:, [0, 2]] <= 200) and np.all(d.boxes[:, [1, 3]] <= 100)
            assert np.all(d.boxes[:, :2] <= d.boxes[:, 2:]) and np.all(d.boxes >= 0)
            assert d.model_id.startswith("tiny@") and d.inference_ms > 0
            assert d.image_stamp_ns == T0 + d.header.sync_id * 100 * MS
        assert svc.stats.get("frames.corrupt") == 1
        st = svc.status()
        assert st.info["shard"]["join_ns"] == T0 + 100 * MS and st.info["imgsz"] == 64
    finally:
        svc.stop()
        svc._shutdown()


def test_raw_camera_images_by_setting(tiny_ckpt):
    bus, svc = fake_service(tiny_ckpt, source="image", conf=0.0005, max_det=2)
    try:
        for seq in (4, 5):
            img = Image.from_bgr(np.full((64, 96, 3), 90 * seq % 255, np.uint8),
                                 Header(stamp_ns=T0 + seq * MS, frame_id="camera", seq=seq))
            bus.put(keys.image("r1", "c0"), img)
            assert wait_for(lambda n=seq: svc.stats.get("frames.detected") == n - 3, 10)
        out = bus.published[keys.detections("r1", "c0")]
        # the frame id sync gives these images (their stamps), so fusion joins the detections
        assert [(d.header.seq, d.header.sync_id) for d in out] == [(4, T0 + 4 * MS), (5, T0 + 5 * MS)]
        assert out[0].centers.shape == (len(out[0]), 2)
    finally:
        svc.stop()
        svc._shutdown()


def test_a_restarted_cameras_images_are_detected_though_their_seqs_start_over(tiny_ckpt):
    # The shard's frame id was the camera's seq in image mode: after a camera restart its seqs
    # 0, 1, ... were still among the recent acks, taken as done, and detected by nobody.
    bus, svc = fake_service(tiny_ckpt, source="image", conf=0.0005, max_det=2)
    try:
        n = 0
        for run in range(2):  # the camera, then the camera restarted: seq 0, 1, 2 again
            for seq in range(3):
                n += 1
                img = Image.from_bgr(np.full((64, 96, 3), 40 * seq, np.uint8),
                                     Header(stamp_ns=T0 + (run * 10 + seq) * 100 * MS, frame_id="camera", seq=seq))
                bus.put(keys.image("r1", "c0"), img)
                assert wait_for(lambda n=n: svc.stats.get("frames.detected") == n, 10), svc.stats.counters()
        out = bus.published[keys.detections("r1", "c0")]
        assert [d.header.seq for d in out] == [0, 1, 2, 0, 1, 2] and len({d.header.sync_id for d in out}) == 6
    finally:
        svc.stop()
        svc._shutdown()


class Gated:
    """A real backend that waits for a gate before its first prediction, so frames pile up behind it."""

    def __init__(self, backend):
        self.backend, self.gate = backend, threading.Event()
        self.imgsz, self.names, self.model_id = backend.imgsz, backend.names, "gated"

    def predict(self, images):
        self.gate.wait(10)
        return self.backend.predict(images)


def test_newest_frame_only_and_what_is_skipped_is_counted(tiny_ckpt):
    st = DetectorSettings(robot="r1", cam="c0", backend="torch", weights=str(tiny_ckpt), imgsz=64, join_grace_ms=0)
    gated = Gated(load_model(st))
    bus = FakeBus()
    svc = Service("detector", st, bus)
    main(svc, backend=gated)
    key_d = keys.detections("r1", "c0")
    try:
        for fid in range(1, 9):
            bus.put(keys.frame("r1", "c0"), synced(fid))
        time.sleep(0.2)
        gated.gate.set()
        assert wait_for(lambda: any(d.header.sync_id == 8 for d in bus.published[key_d]), 10)
        time.sleep(0.2)
        done = [d.header.sync_id for d in bus.published[key_d]]
        assert done[-1] == 8 and len(done) <= 2  # the one in hand (if any), then straight to the newest
        assert svc.stats.get("frames.skipped") == 8 - len(done)
    finally:
        svc.stop()
        svc._shutdown()


def test_settings_refusals_name_the_file(tiny_ckpt, tmp_path):
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"not a checkpoint at all")
    cases = [
        ({"backend": "torch", "weights": str(tmp_path / "missing.pt")}, "missing.pt: no such file"),
        ({"backend": "torch", "weights": str(bad)}, "garbage.pt: not a torch checkpoint: it does not load"),
        ({"backend": "onnx", "weights": str(tiny_ckpt)}, "backend onnx needs a .onnx file"),
        ({"backend": "torch", "weights": str(tiny_ckpt), "imgsz": 100}, "not a multiple of 32"),
    ]
    from services.detector.service import ModelLoadError

    for kw, msg in cases:
        with pytest.raises(ModelLoadError, match=msg):
            load_model(DetectorSettings(**kw))
    # ONNX Runtime runs on the CPU here: a GPU asked of it is refused, not ignored
    with pytest.raises(ValueError, match="device='cuda:0' needs backend=torch"):
        DetectorSettings(backend="onnx", device="cuda:0")
    assert DetectorSettings(backend="torch", device="cuda:0").device == "cuda:0"


def test_process_refuses_to_start_without_usable_weights(tmp_path):
    bad = tmp_path / "wrong.onnx"
    bad.write_bytes(b"\x08\x07 not onnx")
    procs = [spawn(["-m", "services.detector"], peer_env(CABBAGE_BACKEND="torch", CABBAGE_WEIGHTS=str(tmp_path / "nope.pt"))),
             spawn(["-m", "services.detector"], peer_env(CABBAGE_BACKEND="onnx", CABBAGE_WEIGHTS=str(bad)))]
    outs = [p.communicate(timeout=60)[0].decode() for p in procs]
    assert procs[0].returncode != 0 and "nope.pt: no such file" in outs[0], outs[0]
    assert procs[1].returncode != 0 and "wrong.onnx: ONNX Runtime cannot load it" in outs[1], outs[1]
    assert "Traceback" not in outs[0] + outs[1]


def box_iou(a, b):
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), 2)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], 1)
    return inter / (area(a)[:, None] + area(b)[None] - inter)


def test_process_detects_the_simulators_cabbages_with_the_shipped_weights(tmp_path):
    assert DEFAULT_WEIGHTS["onnx"].is_file(), f"the shipped weights {DEFAULT_WEIGHTS['onnx']} are missing"
    from services.sim.sim import FieldSim, labelled_boxes

    port = free_port()
    log = tmp_path / "detector.log"
    proc = spawn(["-m", "services.detector"], peer_env(listen_port=port, CABBAGE_ROBOT="zd", CABBAGE_CAM="c0"), log)
    got = []
    try:
        frame = FieldSim().render(0.0)  # the stack's default field, while the service loads its model
        clear = np.asarray([b.xyxy for b in labelled_boxes(frame, min_visible_px=2000, max_occluded=0.3)],
                           np.float32)
        labelled = np.asarray([b.xyxy for b in labelled_boxes(frame)], np.float32)
        assert len(clear) >= 3  # several plants in full view
        h, w = frame.bgr.shape[:2]
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus:
            assert wait_for(lambda: bus.alive(keys.alive("zd", "detector", "0"), 0.5), 30), log.read_text()
            bus.subscribe(keys.detections("zd", "c0"), Detections, got.append, mode="fifo", depth=16)
            pub = bus.publisher(keys.frame("zd", "c0"), SyncedFrame)
            msg = synced(7, bgr=frame.bgr)
            assert wait_for(lambda: (pub.put(msg), time.sleep(0.3), bool(got))[2], 30), log.read_text()
            d = got[0]
            assert d.header.sync_id == 7 and (d.width, d.height) == (w, h) and d.class_names == ["cabbage"]
            assert len(d) > 0, "no detections"
            recall = (box_iou(clear, d.boxes).max(1) > 0.5).mean()  # plants in full view that were found
            precision = (box_iou(d.boxes, labelled).max(1) > 0.3).mean()  # detections that are cabbages
            assert recall >= 0.6 and precision >= 0.6, (recall, precision, d.boxes, d.scores)
            (_, status), = bus.get(keys.status("zd", "detector", "0"), Status)
            assert status.info["model_id"].startswith("scew-yolov8@")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    assert proc.returncode == 0, log.read_text()


@pytest.mark.parametrize("size, imgsz, want", [
    ((1624, 1240), 320, 4), ((1624, 1240), 640, 2), ((812, 620), 320, 2), ((406, 310), 320, 1),
    ((640, 480), 640, 1), ((1623, 1237), 320, 4), ((20000, 1), 320, 8), ((1, 1), 32, 1),
])
def test_jpeg_reduction_leaves_the_frame_no_smaller_than_the_letterbox_draws_it(size, imgsz, want):
    from services.detector.backends import jpeg_reduction, letterbox_size

    r = jpeg_reduction(*size, imgsz)
    assert r == want
    nw, nh = letterbox_size(*size, imgsz)
    if r > 1:  # (a frame the letterbox enlarges is decoded whole)
        assert -(-size[0] // r) >= nw and -(-size[1] // r) >= nh
    if r < 8:  # the next reduction would be smaller than the letterbox
        assert -(-size[0] // (2 * r)) < nw or -(-size[1] // (2 * r)) < nh


def detect_one(bgr, backend=None, **settings):
    """One JPEG frame through the service on a FakeBus: its Detections and the status info."""
    st = DetectorSettings(robot="r1", cam="c0", join_grace_ms=0, poll_ms=20, **settings)
    bus = FakeBus()
    svc = Service("detector", st, bus)
    main(svc, backend=backend)
    try:
        bus.put(keys.frame("r1", "c0"), synced(1, bgr=bgr))
        assert wait_for(lambda: svc.stats.get("frames.detected") == 1, 20)
        (d,) = bus.published[keys.detections("r1", "c0")]
        return d, svc.status().info
    finally:
        svc.stop()
        svc._shutdown()


def test_a_full_size_jpeg_decoded_reduced_gives_the_same_boxes_in_the_frames_pixels():
    """The shipped model on a full-resolution simulator frame: decoded at 1/4 (the default) or in full,
    the boxes land on the same plants in the frame's own pixels (boxes scaled 3 % off fail it)."""
    from services.sim.sim import FieldSim, labelled_boxes

    frame = FieldSim().render(0.0)
    h, w = frame.bgr.shape[:2]
    clear = np.asarray([b.xyxy for b in labelled_boxes(frame, min_visible_px=2000, max_occluded=0.3)], np.float32)
    out = {}
    for reduce in (True, False):
        d, info = detect_one(frame.bgr, jpeg_reduce=reduce)
        assert (d.width, d.height) == (w, h) and info["jpeg_reduce"] is reduce
        out[reduce] = d.boxes
    reduced, full = out[True], out[False]
    assert len(clear) >= 3 and abs(len(reduced) - len(full)) <= max(2, len(full) // 5)
    # the plants in full view: found by both, and the two boxes of each nearly the same
    for b in clear:
        ir, jf = box_iou(b[None], reduced)[0], box_iou(b[None], full)[0]
        assert ir.max() > 0.6 and jf.max() > 0.6, (b, ir.max(), jf.max())
        pair = box_iou(reduced[ir.argmax()][None], full[jf.argmax()][None])[0, 0]
        assert pair > 0.85, (b, reduced[ir.argmax()], full[jf.argmax()])
    assert np.all(reduced[:, [0, 2]] <= w) and np.all(reduced[:, [1, 3]] <= h) and np.all(reduced >= 0)


class SquareFinder:
    """A stand-in model: the box of the bright area of whatever image it is given, from the area's
    coverage (centroid and size), so a reduced decode's block averages give the same box."""

    imgsz, names, model_id = 320, ["cabbage"], "squares"

    def __init__(self):
        self.shapes = []

    def predict(self, images):
        from services.detector.backends import Prediction

        out = []
        for im in images:
            self.shapes.append(im.shape[:2])
            g = im[..., 1].astype(float) / 255.0
            col, row = g.sum(0), g.sum(1)
            w, h = col.sum() / col.max(), row.sum() / row.max()
            xc = (np.arange(len(col)) + 0.5) @ col / col.sum()
            yc = (np.arange(len(row)) + 0.5) @ row / row.sum()
            out.append(Prediction(np.array([[xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2]], np.float32),
                                  np.ones(1, np.float32), np.zeros(1, np.int64)))
        return out


@pytest.mark.parametrize("box", [(401, 303, 713, 517), (1401, 1003, 1623, 1237)])
def test_a_reduced_decodes_boxes_map_back_to_the_frames_pixels_exactly(box):
    """A 1623 x 1237 JPEG (no multiple of 4) with one bright rectangle, inside or at the corner: the
    model gets the 406 x 310 decode (or the whole frame with jpeg_reduce off) and the published box
    is the rectangle's in the frame's pixels, clipped to the frame (the corner's last decoded block
    reaches past it), within half a pixel either way."""
    W, H = 1623, 1237
    bgr = np.zeros((H, W, 3), np.uint8)
    x0, y0, x1, y1 = box
    bgr[y0:y1, x0:x1] = 255
    for reduce, shape in ((True, (310, 406)), (False, (H, W))):
        model = SquareFinder()
        d, _ = detect_one(bgr, backend=model, jpeg_reduce=reduce)
        assert model.shapes == [shape] and (d.width, d.height) == (W, H)
        np.testing.assert_allclose(d.boxes[0], box, atol=0.5, err_msg=f"jpeg_reduce={reduce}")


def test_a_png_labelled_jpeg_is_decoded_whole_not_counted_corrupt():
    """OpenCV shrinks a PNG with floor sizes: a 1623 x 1237 one at 1/4 came out 405 x 309, which the
    size check called corrupt. What is no JPEG is decoded at full size."""
    import cv2

    W, H = 1623, 1237
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[303:517, 401:713] = 255
    ok, png = cv2.imencode(".png", bgr)
    assert ok
    st = DetectorSettings(robot="r1", cam="c0", join_grace_ms=0, poll_ms=20)
    bus = FakeBus()
    svc = Service("detector", st, bus)
    model = SquareFinder()
    main(svc, backend=model)
    try:
        bus.put(keys.frame("r1", "c0"), synced(1, bgr=bgr, data=png.tobytes()))
        assert wait_for(lambda: svc.stats.get("frames.detected") == 1, 20), svc.stats.counters()
        assert model.shapes == [(H, W)] and svc.stats.get("frames.corrupt") == 0
        (d,) = bus.published[keys.detections("r1", "c0")]
        np.testing.assert_allclose(d.boxes[0], (401, 303, 713, 517), atol=0.5)
    finally:
        svc.stop()
        svc._shutdown()


def test_instance_auto_gives_each_replica_its_own_valid_name():
    import os

    name = DetectorSettings(instance="auto").instance
    assert name.endswith(f"-{os.getpid()}") and keys.alive("r", "detector", name)
    assert DetectorSettings(instance="7").instance == "7"


def test_a_poll_slower_than_half_a_grace_is_refused():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="poll_ms=300 must be at most half of join_grace_ms=500"):
        DetectorSettings(poll_ms=300)
    assert DetectorSettings(poll_ms=300, join_grace_ms=0, leave_grace_ms=0).poll_ms == 300


def test_the_onnx_detector_never_imports_torch():
    """Pre- and post-processing are NumPy: an ONNX detector loads and detects without torch, which
    took 1.9 s of every (re)start and ~200 MiB (and its thread pool spun after each NMS op on the
    cores ORT and the other services need). A fresh interpreter, as a service starts."""
    if not DEFAULT_WEIGHTS["onnx"].is_file():
        pytest.skip("no shipped ONNX weights")
    code = ("import sys, numpy as np\n"
            "from services.detector.service import DetectorSettings, load_model\n"
            "be = load_model(DetectorSettings(backend='onnx', threads=1))\n"
            "(p,) = be.predict([np.full((620, 812, 3), 90, np.uint8)])\n"
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')), p.boxes.shape[1])")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
                         check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]", "4"], out.stdout


def _oversized_jpeg() -> bytes:
    """A real JPEG whose SOF header claims 60000 x 60000 pixels (OpenCV refuses with cv2.error)."""
    import cv2

    data = bytearray(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    i = data.index(b"\xff\xc0")
    data[i + 5:i + 9] = (60000).to_bytes(2, "big") * 2
    return bytes(data)


@pytest.mark.parametrize("data", [b"", _oversized_jpeg()], ids=["empty", "60000x60000"])
def test_jpeg_data_that_opencv_raises_on_is_counted_and_the_worker_goes_on(tiny_ckpt, data):
    """cv2.imdecode raises (not None) on empty data and on a header past its pixel limit: that
    ended the inference worker, and with it the service."""
    bus, svc = fake_service(tiny_ckpt, conf=0.0005)
    try:
        bus.put(keys.frame("r1", "c0"), synced(1, data=data))
        assert wait_for(lambda: svc.stats.get("frames.corrupt") == 1, 5)
        bus.put(keys.frame("r1", "c0"), synced(2))
        assert wait_for(lambda: svc.stats.get("frames.detected") == 1, 5)
        assert not svc.failed_workers and not svc.stopping
    finally:
        svc.stop()
        svc._shutdown()


def test_an_inference_error_of_any_type_is_counted_and_the_worker_goes_on(tiny_ckpt, monkeypatch):
    """ONNX Runtime's errors (InvalidArgument, Fail, ...) are no RuntimeError: the one that came ended
    the worker."""
    from services.detector.backends import TorchBackend

    class Fail(Exception):  # onnxruntime.capi.onnxruntime_pybind11_state.Fail derives from Exception only
        pass

    real, calls = TorchBackend._forward, []

    def fail_once(self, x):
        calls.append(1)
        if len(calls) == 2:  # the first frame's (the first call is the warm-up at start)
            raise Fail("[ONNXRuntimeError] : 1 : FAIL : bad allocation")
        return real(self, x)

    monkeypatch.setattr(TorchBackend, "_forward", fail_once)
    bus, svc = fake_service(tiny_ckpt, conf=0.0005)
    assert calls == [1]
    try:
        bus.put(keys.frame("r1", "c0"), synced(1))
        assert wait_for(lambda: svc.stats.get("frames.failed") == 1, 5)
        assert "Fail: [ONNXRuntimeError]" in svc.stats.reasons()["frames.failed"]
        bus.put(keys.frame("r1", "c0"), synced(2))
        assert wait_for(lambda: svc.stats.get("frames.detected") == 1, 5)
        assert not svc.failed_workers
    finally:
        svc.stop()
        svc._shutdown()


def _bad_checkpoints(tmp, good: dict) -> dict:
    import torch

    out = {}
    for name, obj in {"state_dict_a_list": {**good, "state_dict": [1, 2]},
                      "model_config_a_list": {**good, "model_config": [1]},
                      "imgsz_a_word": {**good, "train_config": {"imgsz": "big"}},
                      "imgsz_not_32": {**good, "train_config": {"imgsz": 100}}}.items():
        torch.save(obj, tmp / f"{name}.pt")
        out[name] = tmp / f"{name}.pt"
    # a pickle that needs another program's classes, as Ultralytics' own yolov8n.pt does
    import importlib
    import sys

    (tmp / "not_cabbage_mod.py").write_text("class Model:\n    pass\n")
    sys.path.insert(0, str(tmp))
    try:
        mod = importlib.import_module("not_cabbage_mod")
        torch.save({"model": mod.Model()}, tmp / "foreign.pt")
    finally:
        sys.path.remove(str(tmp))
        sys.modules.pop("not_cabbage_mod", None)
    out["foreign"] = tmp / "foreign.pt"
    return out


def test_weights_that_are_not_ours_are_named_not_a_traceback(tmp_path, tiny_ckpt):
    import torch

    from services.detector.service import ModelLoadError

    good = torch.load(tiny_ckpt, weights_only=False)
    for name, path in _bad_checkpoints(tmp_path, good).items():
        with pytest.raises(ModelLoadError, match=str(path)) as info:
            load_model(DetectorSettings(backend="torch", weights=str(path)))
        assert "cabbage detector checkpoint" in str(info.value) or "imgsz" in str(info.value), (name, info.value)


def test_onnx_metadata_that_does_not_parse_or_fit_its_graph_is_named(tmp_path):
    import onnx

    from services.detector.service import ModelLoadError

    shipped = DEFAULT_WEIGHTS["onnx"]
    if not shipped.exists():
        pytest.skip(f"{shipped} not shipped")
    base = onnx.load(str(shipped))
    size = next(p.value for p in base.metadata_props if p.key == "cabbage_imgsz")
    for name, kv, reason in (("json", {"cabbage_model_config": "{not json"}, "bad cabbage metadata"),
                             ("imgsz", {"cabbage_imgsz": "six-forty"}, "bad cabbage metadata"),
                             ("size", {"cabbage_imgsz": str(int(size) * 2)}, f"its graph takes {size}x{size} input")):
        m = onnx.ModelProto()
        m.CopyFrom(base)
        for p in m.metadata_props:
            if p.key in kv:
                p.value = kv[p.key]
        onnx.save(m, str(tmp_path / f"{name}.onnx"))
        with pytest.raises(ModelLoadError, match=reason):
            load_model(DetectorSettings(backend="onnx", weights=str(tmp_path / f"{name}.onnx")))


def test_every_frame_a_hung_peer_held_is_taken_over_and_detected(tiny_ckpt):
    """A peer whose token stays but that publishes nothing: its frames are taken over, several at
    once. Through the newest-only slot all but the newest of them were skipped; they now wait in a
    FIFO of their own and every one is detected. Its first publish makes it a member again."""
    bus = FakeBus()
    peer = {"cam": "c0", "source": "frame", "shard": {"join_ns": 0, "leave_ns": None}}
    bus.token(keys.alive("r1", "detector", "p"))
    bus.queryable(keys.status("r1", "detector", "p"),
                  lambda: Status(service="detector", instance="p", robot="r1", pid=1, uptime_s=1.0, info=peer))
    st = DetectorSettings(robot="r1", cam="c0", backend="torch", weights=str(tiny_ckpt), imgsz=64, join_grace_ms=0,
                          poll_ms=20, stall_frames=8)
    svc = Service("detector", st, bus)
    main(svc)
    key_d = keys.detections("r1", "c0")
    try:
        for fid in range(1, 25):
            bus.put(keys.frame("r1", "c0"), synced(fid))
            time.sleep(0.05)
        assert wait_for(lambda: len(bus.published[key_d]) >= 24, 10)
        time.sleep(0.2)
        done = Counter(d.header.sync_id for d in bus.published[key_d])
        assert done == Counter(range(1, 25)), done
        taken = svc.stats.get("frames.taken_over")
        assert taken >= 3 and svc.stats.get("shard.takeover") == taken, svc.stats.snapshot()
        assert svc.stats.get("shard.stalled_peers") == 1 and svc.stats.get("frames.skipped") == 0
        # the peer publishes again: a member as it announces itself
        d = bus.published[key_d][-1]
        bus.put(key_d, d.model_copy(update={"instance": "p", "header": d.header.model_copy(update={"sync_id": 25}),
                                            "image_stamp_ns": synced(25).header.stamp_ns}))
        assert wait_for(lambda: svc.stats.get("shard.resumed_peers") == 1, 5)
        assert svc.status().info["members"]["p"]["stalled"] is False
    finally:
        svc.stop()
        svc._shutdown()


def test_a_model_that_fails_at_its_warm_up_stops_the_start_with_the_reason(tiny_ckpt, monkeypatch):
    """The warm-up inference runs before anything is subscribed (a first inference of seconds made
    the peers take a newcomer for hung); a model that cannot run at all is named there."""
    from services.detector.backends import TorchBackend
    from shared.service import StartError

    def broken(self, x):
        raise RuntimeError("CUDA error: no kernel image is available")

    monkeypatch.setattr(TorchBackend, "_forward", broken)
    with pytest.raises(StartError, match=r"the model tiny@\w+ fails on a blank 64x64 image: RuntimeError: CUDA error"):
        fake_service(tiny_ckpt)


def test_jobs_take_turns_when_own_and_taken_over_frames_both_wait():
    """A busy instance's own slot is full again before each inference ends: with own frames always
    first, the frames it took over waited for good, counted nowhere (a review's repro: 80 own frames
    detected in 3 s, none of the 5 taken over)."""
    from services.detector.service import Job, Jobs

    img = synced(1).image
    jobs = Jobs(takeover_depth=3)

    def job(fid, takeover=False):
        return Job(fid, img, fid, fid, takeover=takeover)

    assert [jobs.offer(job(f, True)) for f in (1, 2, 3)] == [None, None, None]
    assert jobs.offer(job(4, True)).fid == 1  # the FIFO is full: its oldest goes (counted by the caller)
    served, skipped = [], []
    for own in range(10, 16):  # the own slot is refilled before every get
        out = jobs.offer(job(own))
        if out is not None:
            skipped.append(out.fid)  # the newest-only slot overwrites its own
        served.append(jobs.get(0).fid)
    assert served == [10, 2, 12, 3, 14, 4] and skipped == [11, 13]  # turns while both wait, own first
    assert [jobs.get(0).fid, jobs.get(0), len(jobs)] == [15, None, 0]
    # closed when the worker stops: what waits is dropped (counted), what comes later is handed back
    jobs.offer(job(20))
    jobs.offer(job(21, True))
    assert jobs.close() == 2 and len(jobs) == 0
    late = job(22, True)
    assert jobs.offer(late) is late and jobs.get(0) is None


class DeferredBus(FakeBus):
    """Status replies held back until ``deliver`` hands them over, in the order it is told."""

    def __init__(self):
        super().__init__()
        self.held: list[tuple[object, str, Status]] = []

    def get_each(self, selector, schema, on_reply, timeout=2.0):
        self.held += [(on_reply, key, msg) for key, msg in self.get(selector, schema, timeout)]

    def deliver(self, order) -> list[Status]:
        items, self.held = self.held, []
        for on_reply, key, msg in order(items):
            on_reply(key, msg)
        return [msg for _, _, msg in items]


def test_a_peers_older_reply_coming_after_a_newer_one_is_skipped(tiny_ckpt):
    """Status queries overlap (one peer that does not answer holds each for 1 s), so a peer's older
    reply can come after its newer one; applied, it wound the peer's leave stamp back."""
    bus = DeferredBus()
    shard = {"join_ns": 0, "leave_ns": None}
    bus.token(keys.alive("r1", "detector", "p"))
    bus.queryable(keys.status("r1", "detector", "p"), lambda: Status(
        service="detector", instance="p", robot="r1", pid=1, uptime_s=1.0,
        info={"cam": "c0", "source": "frame", "shard": dict(shard)}))
    st = DetectorSettings(robot="r1", cam="c0", backend="torch", weights=str(tiny_ckpt), imgsz=64, join_grace_ms=0,
                          leave_grace_ms=0, poll_ms=20)
    svc = Service("detector", st, bus)
    main(svc)
    try:
        assert svc.status().info["members"]["p"]["leave_ns"] is None  # the start's poll waits for its replies
        bus.deliver(list)
        assert wait_for(lambda: sum(m.instance == "p" for _, _, m in bus.held) >= 2, 5)
        shard["leave_ns"] = 5_000
        n = len(bus.held)
        assert wait_for(lambda: len(bus.held) >= n + 4, 5)
        replies = [m for m in bus.deliver(reversed) if m.instance == "p"]  # the newest reply first
        assert replies[-1].info["shard"]["leave_ns"] == 5_000
        assert svc.status().info["members"]["p"]["leave_ns"] == 5_000
        assert svc.stats.get("shard.stale_replies") == len(replies) - 1
    finally:
        svc.stop()
        svc._shutdown()


def test_the_share_setting_is_announced_and_a_bad_one_refused(tiny_ckpt):
    from pydantic import ValidationError

    _bus, svc = fake_service(tiny_ckpt, share=4)
    try:
        info = svc.status().info
        assert info["shard"]["share"] == 4.0 and info["members"]["0"]["share"] == 4.0
    finally:
        svc.stop()
        svc._shutdown()
    for bad in (0, -1, float("nan"), float("inf"), 1001):
        with pytest.raises(ValidationError, match="share"):
            DetectorSettings(share=bad)
