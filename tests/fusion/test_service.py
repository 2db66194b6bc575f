"""Joining by frame id, the service on the fake bus, and the real process over real Zenoh."""

import random
import time

import numpy as np
import pytest

from services.fusion import synthetic as sy
from services.fusion.calib_io import write_camera_info
from services.fusion.join import FrameJoiner
from services.fusion.service import FusionSettings, main
from shared import keys
from shared.bus import ZenohBus
from shared.codec import encoding_of
from shared.fakebus import FakeBus
from shared.schemas import Detections, Header, Image, Objects, PointCloud, Status, SyncedFrame
from shared.service import Service, StartError, wait_for
from shared.testing import free_port, peer_env, peer_settings, spawn, terminate

MS = 1_000_000
T0 = 1_765_000_000 * 1_000_000_000
CAM = sy.paper_camera()
EXT = sy.rig_extrinsic(0.08)


# --- the joiner ----------------------------------------------------------------------------------


def test_joiner_pairs_shuffled_arrivals_from_several_instances():
    rnd = random.Random(0)
    j = FrameJoiner(max_frames=64, max_wait_ns=10**12)
    events = [("f", i) for i in range(40)] + [("d", i, f"det{i % 3}") for i in range(40)]
    rnd.shuffle(events)
    pairs = []
    for t, ev in enumerate(events):
        if ev[0] == "f":
            pairs += j.add_frame(ev[1], f"frame{ev[1]}", t)
        else:
            pairs += j.add_detections(ev[1], ev[2], f"dets{ev[1]}", t)
    assert sorted(pairs) == sorted((f"frame{i}", f"dets{i}") for i in range(40))
    assert j.counts["joined"] == 40 and j.pending() == 0


def test_joiner_bounded_wait_late_duplicate_and_unused_are_counted():
    j = FrameJoiner(max_frames=2, max_wait_ns=100, max_pending=2)
    assert j.add_detections(5, "a", "d5", now_ns=0) == []  # frame 5 not here yet: waits
    assert j.add_frame(5, "f5", now_ns=50) == [("f5", "d5")]  # arrives within the wait
    assert j.add_detections(5, "a", "again", now_ns=60) == []  # same frame again
    assert j.add_detections(5, "b", "d5b", now_ns=61) == []  # another replica took it over: one result
    assert j.counts["duplicate"] == 2
    j.add_detections(9, "a", "d9", now_ns=70)
    j.expire(now_ns=171)  # frame 9 never came
    assert j.counts["expired"] == 1
    j.add_frame(6, "f6", 200)
    j.add_frame(7, "f7", 210)  # evicts 5 (joined) ...
    j.add_frame(8, "f8", 220)  # ... and 6 (never joined)
    assert j.counts["frames_unused"] == 1
    assert j.add_detections(6, "a", "d6", 230) == [] and j.counts["late"] == 1
    for k in (20, 21, 22):
        j.add_detections(k, "a", k, 240)
    assert j.counts["overflow"] == 1 and j.pending() == 2


def test_joiner_after_the_camera_clock_steps_back_detections_before_their_frame_still_join():
    """Ids are image stamps: a restarted camera starts them over far below the evicted ones."""
    s = 1_000_000_000
    j = FrameJoiner(max_frames=4, max_wait_ns=10 * s)
    for k in range(10):  # the old clock: frames at 1000-1009 s, each joined
        j.add_frame((1000 + k) * s, f"f{k}", k)
        j.add_detections((1000 + k) * s, "a", f"d{k}", k)
    assert j.counts["joined"] == 10
    pairs = []
    for k in range(10):  # the new clock from 10 s: detections first, then their frame
        pairs += j.add_detections((10 + k) * s, "a", f"n{k}", 100 + k)
        pairs += j.add_frame((10 + k) * s, f"g{k}", 100 + k)
    assert pairs == [(f"g{k}", f"n{k}") for k in range(10)] and j.counts["late"] == 0
    # lateness itself is still seen on the new clock: frame 10 s was evicted long ago
    assert j.add_detections(10 * s, "b", "late", 200) == [] and j.counts["late"] == 1
    with pytest.raises(ValueError):
        FrameJoiner(max_frames=0)


def test_joiner_one_frame_stamped_ahead_does_not_make_the_next_ones_late():
    """Lateness was 'id at or below the highest id ever evicted': one frame stamped 5 s ahead, once
    evicted, made every detections-before-frame message after it late (16 of 50 frames out)."""
    s = 1_000_000_000
    j = FrameJoiner(max_frames=4, max_wait_ns=s)
    pairs = []
    j.add_frame(1005 * s, "ahead", 0)  # a frame 5 s ahead, never joined
    for k in range(50):  # 10 Hz from 1000 s, detections before their frame
        fid = 1000 * s + k * s // 10
        pairs += j.add_detections(fid, "a", f"d{k}", k)
        pairs += j.add_frame(fid, f"f{k}", k)
    assert len(pairs) == 50 and j.counts["late"] == 0


def test_joiner_a_frame_published_again_after_its_eviction_is_not_held_again():
    """Its copy pushed out a frame still waiting, and its detections joined it a second time."""
    j = FrameJoiner(max_frames=2, max_wait_ns=100)
    assert j.add_frame(1, "f1", 0) == [] and j.add_detections(1, "a", "d1", 0) == [("f1", "d1")]
    j.add_frame(2, "f2", 1)
    j.add_frame(3, "f3", 2)  # evicts 1
    assert j.seen(1) and not j.has_frame(1)
    assert j.add_frame(1, "f1 again", 3) == [] and j.has_frame(2)  # 2 is still held
    assert j.add_detections(1, "b", "d1 again", 4) == [] and j.counts["late"] == 1
    assert j.add_detections(2, "a", "d2", 5) == [("f2", "d2")]


# --- the service on the fake bus -----------------------------------------------------------------


def make_scene(seed=0):
    rng = np.random.default_rng(seed)
    # far enough apart in the image that no head hides part of another
    targets = [sy.ranging_target([1.2 + 0.2 * i, -0.3 + 0.3 * i, 0.05], 0.07, CAM, EXT, i) for i in range(3)]
    scene = sy.Scene([t.sphere for t in targets], [sy.Plane(np.array([0, 0, -0.3]), np.array([0, 0, 1.0]))])
    return rng, targets, scene


def frame_msg(fid, pts, seq=0):
    n = len(pts)
    cloud = PointCloud(header=Header(stamp_ns=T0 + fid * 100 * MS, frame_id="livox", seq=seq),
                       device_stamp_ns=fid * 100 * MS, xyz=np.ascontiguousarray(pts, np.float32),
                       reflectivity=np.zeros(n, np.uint8), tag=np.zeros(n, np.uint8),
                       t_offset_ns=np.zeros(n, np.uint32))
    img = Image.from_bgr(np.zeros((2, 2, 3), np.uint8), Header(stamp_ns=T0 + fid * 100 * MS, frame_id="camera"),
                         encoding="bgr8")
    return SyncedFrame(header=Header(stamp_ns=T0 + fid * 100 * MS, frame_id="camera", seq=seq, sync_id=fid),
                       image=img, cloud=cloud, interval_ns=0)


def dets_msg(fid, boxes, instance="0", width=CAM.width, height=CAM.height):
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(b)
    return Detections(header=Header(stamp_ns=T0 + fid * 100 * MS + 30 * MS, frame_id="camera", sync_id=fid),
                      image_stamp_ns=T0 + fid * 100 * MS, width=width, height=height, boxes=b,
                      scores=np.full(n, 0.9, np.float32), class_ids=np.zeros(n, np.int32),
                      class_names=["cabbage"], model_id="test", instance=instance)


def fake_service(calib, **kw):
    st = FusionSettings(robot="r1", cam="c0", camera_info=str(calib / "camera.yaml"),
                        extrinsic=str(calib / "extrinsic.yaml"), **kw)
    bus = FakeBus()
    svc = Service("fusion", st, bus)
    main(svc)
    return bus, svc


def test_service_fuses_out_of_order_detections_and_publishes_every_detection(calib):
    bus, svc = fake_service(calib)
    rng, targets, scene = make_scene()
    boxes = [t.box for t in targets] + [[10.0, 10.0, 40.0, 40.0]]  # last: sky, no points
    # detections of frame 2 arrive before the frame; frame 1's after it; frame 3's never
    bus.put(keys.detections("r1", "c0"), dets_msg(2, boxes, instance="1"))
    for fid in (1, 2, 3):
        bus.put(keys.frame("r1", "c0"), frame_msg(fid, sy.scan(scene, rng)))
    bus.put(keys.detections("r1", "c0"), dets_msg(1, boxes, instance="0"))
    out = bus.published[keys.objects("r1", "c0")]
    assert sorted(o.header.sync_id for o in out) == [1, 2]
    for msg in out:
        assert isinstance(msg, Objects) and msg.n_detections == 4 and len(msg.objects) == 4
        for obj, tg in zip(msg.objects[:3], targets):
            assert obj.status == "ok" and obj.method == "robust"
            assert np.linalg.norm(np.array(obj.position_lidar) - tg.truth_lidar) < 0.02
            assert obj.n_points >= 5 and obj.sigma_m > 0 and 0.05 < obj.head_size_m < 0.25
        assert msg.objects[3].status == "no-range" and msg.objects[3].position_lidar is None
        assert msg.unlocated == 1
    c = svc.stats.counters()
    assert c["objects"] == 2 and c["located"] == 6 and c["no_range"] == 2 and c["join.joined"] == 2


def test_service_times_each_arrival_from_its_images_stamp(calib, monkeypatch):
    """frame_in / detections_in: the image's stamp to the arrival of its frame / detections (not
    the detections' own publish stamp); rejected messages are not timed."""
    import types

    import services.fusion.service as fusion_service

    now = T0 + 1000 * MS
    monkeypatch.setattr(fusion_service, "time", types.SimpleNamespace(
        time_ns=lambda: now, perf_counter=time.perf_counter, monotonic_ns=time.monotonic_ns))
    bus, svc = fake_service(calib)
    rng, targets, scene = make_scene()
    boxes = [t.box for t in targets]
    for fid in (1, 2, 3):  # images at T0 + 100, 200, 300 ms
        bus.put(keys.frame("r1", "c0"), frame_msg(fid, sy.scan(scene, rng)))
    for fid in (1, 2):  # published 30 ms after their images (dets_msg): that is not what is timed
        bus.put(keys.detections("r1", "c0"), dets_msg(fid, boxes))
    bus.put(keys.detections("r1", "c0"), dets_msg(3, boxes, width=CAM.width + 1))  # rejected: not timed
    lat = svc.stats.latencies()
    assert (lat["frame_in"]["n"], lat["frame_in"]["p50"], lat["frame_in"]["max"]) == (3, 800.0, 900.0)
    assert (lat["detections_in"]["n"], lat["detections_in"]["p50"], lat["detections_in"]["max"]) == (2, 850.0, 900.0)
    assert svc.stats.counters()["rejected.detections"] == 1 and lat["end_to_end"]["n"] == 2


def test_service_counts_bad_input_and_keeps_going(calib):
    bus, svc = fake_service(calib, max_frames=2)
    rng, targets, scene = make_scene(1)
    key_f, key_d = keys.frame("r1", "c0"), keys.detections("r1", "c0")
    pts = sy.scan(scene, rng)
    dirty = pts.copy()
    dirty[::100] = np.nan
    bus.put(key_f, frame_msg(1, dirty))
    bus.put(key_f, frame_msg(2, np.zeros((0, 3), np.float32)))  # a frame without points
    bus.inject(key_d, b"\x93not a message", encoding_of(Detections))  # malformed payload
    bus.put(key_d, dets_msg(1, [targets[0].box, [-500, -500, -100, -100]]))  # second box outside
    bus.put(key_d, dets_msg(2, [targets[0].box]))
    bus.put(key_d, dets_msg(1, [targets[0].box], width=640, height=480))  # wrong image size
    bus.put(key_f, frame_msg(3, pts))
    bus.put(key_f, frame_msg(4, pts))  # evicts frames 1 and 2
    bus.put(key_d, dets_msg(1, [targets[0].box], instance="late"))  # its frame is gone
    out = {o.header.sync_id: o for o in bus.published[keys.objects("r1", "c0")]}
    assert out[1].objects[0].status == "ok" and out[1].objects[1].status == "outside-image"
    assert out[2].objects[0].status == "no-range" and out[2].objects[0].n_points == 0
    c = svc.stats.counters()
    assert c["points_nonfinite"] == len(dirty[::100]) and c["frames_empty"] == 1
    # each box once: located, without a range (frame 2 has no points), or outside the image
    assert c["boxes_outside"] == 1 and c["no_range"] == 1 and c["located"] == 1
    assert c["detections.malformed"] == 1
    assert c["rejected.detections"] == 1 and c["join.late"] == 1


def test_service_refuses_bad_calibration_with_the_file_name(tmp_path):
    write_camera_info(tmp_path / "camera.yaml", CAM)
    (tmp_path / "extrinsic.yaml").write_text("rotation: [[2, 0, 0], [0, 2, 0], [0, 0, 2]]\ntranslation: [0, 0, 0]\n")
    st = FusionSettings(camera_info=str(tmp_path / "camera.yaml"), extrinsic=str(tmp_path / "extrinsic.yaml"))
    with pytest.raises(StartError, match="extrinsic.yaml.*not orthonormal"):
        main(Service("fusion", st, FakeBus()))


@pytest.mark.parametrize("camera_yaml, reason", [
    # a model the robust method cannot undistort: accepted at start, then every frame raised in the
    # callback (a handler error) and nothing was ever published
    ("distortion_model: equidistant\ndistortion_coefficients: {rows: 1, cols: 4, data: [0.1, 0, 0, 0]}",
     "camera.yaml.*'equidistant' is not plumb_bob.*method=paper"),
    ("distortion_model: fisheye\ndistortion_coefficients: {rows: 1, cols: 4, data: [0.1, 0, 0, 0]}",
     "camera.yaml.*'fisheye' is none of ROS's"),
    ("distortion_model: rational_polynomial\n"
     + "distortion_coefficients: {rows: 1, cols: 8, data: [0, 0, 0, 0, 0, 0.1, 0, 0]}",
     "camera.yaml.*k4..k6 is not supported"),
    # numbers that raised OverflowError / ValueError past the reader: a traceback and exit 1
    ("image_width: .inf", "camera.yaml: image_width: inf is not a whole number of pixels"),
    ("image_width: 160.9", "camera.yaml: image_width: 160.9 is not a whole number of pixels"),
    ("distortion_coefficients: {rows: -1, cols: -5, data: [0, 0, 0, 0, 0]}", "camera.yaml.*must be >= 0"),
])
def test_service_refuses_a_camera_info_it_cannot_use_at_start(calib, camera_yaml, reason):
    import yaml

    doc = yaml.safe_load((calib / "camera.yaml").read_text())
    doc.update(yaml.safe_load(camera_yaml))
    (calib / "camera.yaml").write_text(yaml.safe_dump(doc))
    st = FusionSettings(camera_info=str(calib / "camera.yaml"), extrinsic=str(calib / "extrinsic.yaml"))
    with pytest.raises(StartError, match=reason):
        main(Service("fusion", st, FakeBus()))


def test_service_refuses_an_inverted_or_millimetre_extrinsic(calib):
    from services.fusion.calib_io import read_extrinsic, write_extrinsic

    ext = read_extrinsic(calib / "extrinsic.yaml")
    st = FusionSettings(camera_info=str(calib / "camera.yaml"), extrinsic=str(calib / "inv.yaml"))
    write_extrinsic(calib / "inv.yaml", ext.inverse())  # what our own inverse() writes
    with pytest.raises(StartError, match="inv.yaml: it says T_lidar_camera.*invert it"):
        main(Service("fusion", st, FakeBus()))
    write_extrinsic(calib / "inv.yaml", type(ext)(ext.R, ext.t * 1000))
    with pytest.raises(StartError, match="inv.yaml: translation .* it is in metres"):
        main(Service("fusion", st, FakeBus()))


def test_service_says_what_it_ignores(calib, caplog):
    caplog.set_level("WARNING")
    _, svc = fake_service(calib, accumulate_frames=20, lidar_in_child="/nonexistent/base_lidar.yaml")
    try:
        msgs = " ".join(r.getMessage() for r in caplog.records)
        assert "accumulate_frames=20 reaches 2000 ms back" in msgs and "at most 12 frames" in msgs
        assert "lidar_in_child /nonexistent/base_lidar.yaml is only read with odometry=true" in msgs
    finally:
        svc.stop()
        svc._shutdown()
    from services.fusion.service import fuser_from

    st = FusionSettings(camera_info=str(calib / "camera.yaml"), extrinsic=str(calib / "extrinsic.yaml"),
                        accumulate_frames=20, accumulate_max_age_ms=2100)
    acc = fuser_from(st).accumulator
    for k in range(25):  # a still platform, 10 Hz: 20 frames of the last 2.1 s are merged
        merged = acc.add(np.full((10, 3), float(k), np.float32), k * 100 * MS)
    assert len(acc) == 20 and len(merged) == 200


def test_service_refuses_a_lidar_in_child_file_of_another_frame(calib):
    (calib / "base_lidar.yaml").write_text("parent_frame: base_footprint\nchild_frame: lidar\n"
                                           "rotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\ntranslation: [0.3, 0, 0.5]\n")
    st = FusionSettings(camera_info=str(calib / "camera.yaml"), extrinsic=str(calib / "extrinsic.yaml"),
                        odometry=True, odometry_child_frame="base_link", lidar_in_child=str(calib / "base_lidar.yaml"))
    with pytest.raises(StartError, match="base_lidar.yaml.*'base_footprint'.*'base_link'"):
        main(Service("fusion", st, FakeBus()))
    # the camera-LiDAR extrinsic by mistake: our tools write it with parent_frame: camera
    st = st.model_copy(update={"lidar_in_child": str(calib / "extrinsic.yaml")})
    with pytest.raises(StartError, match="extrinsic.yaml.*'camera'.*'base_link'"):
        main(Service("fusion", st, FakeBus()))


def test_accumulation_in_the_service_narrows_sigma(calib):
    rng, targets, scene = make_scene(2)
    clouds = [sy.scan(scene, rng) for _ in range(5)]
    sig = {}
    for n in (1, 5):
        bus, _ = fake_service(calib, accumulate_frames=n)
        for fid, pts in enumerate(clouds):
            bus.put(keys.frame("r1", "c0"), frame_msg(fid, pts))
        bus.put(keys.detections("r1", "c0"), dets_msg(4, [t.box for t in targets]))
        (msg,) = bus.published[keys.objects("r1", "c0")]
        sig[n] = np.array([o.sigma_m for o in msg.objects])
    assert np.all(sig[5] < sig[1] * 0.7)  # ~1/sqrt(5) with five frames


# --- the real process over real Zenoh --------------------------------------------------------------


def test_fusion_process_over_real_zenoh(calib, tmp_path):
    port = free_port()
    env = peer_env(listen_port=port, CABBAGE_ROBOT="zf", CABBAGE_CAM="c0", CABBAGE_STATUS_PERIOD_S="0.3",
                   CABBAGE_CAMERA_INFO=str(calib / "camera.yaml"), CABBAGE_EXTRINSIC=str(calib / "extrinsic.yaml"))
    log = tmp_path / "fusion.log"
    proc = spawn(["-m", "services.fusion"], env, log)
    got = []
    rng, targets, scene = make_scene(3)
    try:
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus:
            assert wait_for(lambda: bus.alive(keys.alive("zf", "fusion", "0"), 0.5), 20), log.read_text()
            bus.subscribe(keys.objects("zf", "c0"), Objects, got.append, mode="fifo", depth=64)
            fpub = bus.publisher(keys.frame("zf", "c0"), SyncedFrame)
            dpub = bus.publisher(keys.detections("zf", "c0"), Detections, qos="block")
            time.sleep(0.5)  # let the subscription reach the service's session
            for fid in range(5):
                if fid % 2:  # odd frames: detections first
                    dpub.put(dets_msg(fid, [t.box for t in targets], instance=str(fid % 2)))
                fpub.put(frame_msg(fid, sy.scan(scene, rng)))
                time.sleep(0.02)
                if not fid % 2:
                    dpub.put(dets_msg(fid, [t.box for t in targets], instance=str(fid % 2)))
                time.sleep(0.03)
            assert wait_for(lambda: len(got) >= 5, 10), log.read_text()
            status = bus.get(keys.status("zf", "fusion", "0"), Status, timeout=2.0)
            assert status and status[0][1].counters["objects"] >= 5
            rc, took = terminate(proc)
            assert rc == 0 and took < 1.5
    finally:
        if proc.poll() is None:
            proc.kill()
    assert sorted(o.header.sync_id for o in got) == list(range(5))
    for msg in got:
        assert len(msg.objects) == len(targets) == msg.n_detections
        for obj, tg in zip(msg.objects, targets):
            assert obj.status == "ok"
            assert np.linalg.norm(np.array(obj.position_lidar) - tg.truth_lidar) < 0.02


def test_process_exits_with_a_clear_message_on_a_missing_calibration(tmp_path):
    env = peer_env(CABBAGE_CAMERA_INFO=str(tmp_path / "missing.yaml"), CABBAGE_EXTRINSIC=str(tmp_path / "e.yaml"))
    proc = spawn(["-m", "services.fusion"], env)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode != 0
    assert b"missing.yaml" in out and b"cannot read" in out
