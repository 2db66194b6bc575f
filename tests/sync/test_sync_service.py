"""The sync service's logic on the fake bus, and the real process over real Zenoh."""

import time

import numpy as np
import pytest

from services.sync.core import FrameSync, SyncFrameError, SyncParams
from services.sync.service import SyncSettings, main
from shared import keys
from shared.bus import ZenohBus
from shared.codec import encoding_of
from shared.fakebus import FakeBus
from shared.schemas import Header, Image, PointCloud, Status, SyncedFrame
from shared.service import Service, wait_for
from shared.testing import free_port, peer_env, peer_settings, spawn, terminate

MS = 1_000_000
T0 = 1_765_000_000 * 1_000_000_000


def image(t_ms, seq=0):
    bgr = np.full((4, 6, 3), seq % 255, np.uint8)
    return Image.from_bgr(bgr, Header(stamp_ns=T0 + int(t_ms * MS), frame_id="camera", seq=seq), encoding="bgr8")


def cloud(t_ms, seq=0, n=100, period_ms=100):
    off = (np.arange(n, dtype=np.int64) * period_ms * MS // n).astype(np.uint32)
    return PointCloud(header=Header(stamp_ns=T0 + int(t_ms * MS), frame_id="livox", seq=seq),
                      device_stamp_ns=int(t_ms * MS), period_ns=period_ms * MS,
                      xyz=np.column_stack([np.full(n, seq, np.float32), np.zeros((n, 2), np.float32)]),
                      reflectivity=np.zeros(n, np.uint8), tag=np.zeros(n, np.uint8), t_offset_ns=off)


def fake_service(**kw):
    st = SyncSettings(robot="r1", cam="c0", lidar="l0", **kw)
    bus = FakeBus()
    svc = Service("sync", st, bus)
    main(svc)
    return bus, svc


def feed_30hz_camera_10hz_lidar(bus, seconds=1.0, cam_lag_ms=0.0):
    """Camera at 30 Hz, LiDAR at 10 Hz; each message is put when it would arrive."""
    events = []
    for i in range(int(30 * seconds)):
        events.append((i * 33.3 + 5 + cam_lag_ms, "img", image(i * 33.3, seq=i)))
    for k in range(int(10 * seconds)):
        events.append((k * 100 + 100 + 15, "cloud", cloud(k * 100, seq=k)))  # sent after the frame ends
    for _, kind, msg in sorted(events, key=lambda e: e[0]):
        bus.put(keys.image("r1", "c0") if kind == "img" else keys.cloud("r1", "l0"), msg)


def test_nearest_pairs_each_lidar_frame_with_its_closest_image():
    bus, svc = fake_service(max_interval_ms=50)
    feed_30hz_camera_10hz_lidar(bus)
    frames = bus.published[keys.frame("r1", "c0")]
    assert len(frames) >= 8
    for f in frames:
        assert isinstance(f, SyncedFrame) and f.mode == "nearest"
        centre = f.cloud.header.stamp_ns + 50 * MS  # cloud_stamp="middle"
        assert f.interval_ns == f.image.header.stamp_ns - centre
        assert abs(f.interval_ns) <= 18.4 * MS  # half a 33.3 ms period, times 1 + age penalty at most
        assert f.header.sync_id == f.image.header.stamp_ns
    # Each LiDAR frame k (centre c = k*100+50 ms) got the image before or after c, the later one
    # only when it is closer even after the age penalty: (after - c) * 1.1 < (c - before).
    for f in frames:
        k = int(f.cloud.xyz[0, 0])
        c = k * 100 + 50
        before = max(i for i in range(30) if i * 33.3 <= c)
        after = before + 1
        want = after if (after * 33.3 - c) * 1.1 < c - before * 33.3 else before
        assert f.image.header.seq == want
    c = svc.stats.counters()
    assert c["frames"] == len(frames)
    assert c["unmatched.image"] >= 15  # 30 images, 10 clouds: most images have no partner


def test_camera_offset_shifts_the_match():
    # The camera stamps 40 ms late: without the offset, pairs are off by one image.
    bus, _ = fake_service(max_interval_ms=50, camera_offset_ms=-40)
    events = [(i * 33.3 + 40, image(i * 33.3 + 40, seq=i)) for i in range(30)]
    feed = sorted([(t, "img", m) for t, m in events] + [(k * 100 + 115, "cloud", cloud(k * 100, seq=k))
                                                         for k in range(10)], key=lambda e: e[0])
    for _, kind, msg in feed:
        bus.put(keys.image("r1", "c0") if kind == "img" else keys.cloud("r1", "l0"), msg)
    frames = bus.published[keys.frame("r1", "c0")]
    assert frames
    for f in frames:
        assert abs(f.interval_ns) <= 18.4 * MS
        # interval is measured after correction: image stamp - 40 ms - cloud centre
        assert f.interval_ns == f.image.header.stamp_ns - 40 * MS - (f.cloud.header.stamp_ns + 50 * MS)
        # the image's instant on the LiDAR's clock, which fusion deskews the cloud to
        assert f.instant_ns == f.image_instant_ns() == f.header.stamp_ns - 40 * MS


def test_max_interval_refuses_far_pairs_and_counts_them():
    bus, svc = fake_service(max_interval_ms=10)
    # Images 30 ms away from every cloud centre: nothing may be paired.
    for k in range(6):
        bus.put(keys.image("r1", "c0"), image(k * 100 + 20, seq=k))
        bus.put(keys.cloud("r1", "l0"), cloud(k * 100, seq=k))
    assert not bus.published[keys.frame("r1", "c0")]
    c = svc.stats.counters()
    assert c["too_far.image"] + c["too_far.cloud"] >= 5


def test_window_mode_cuts_points_around_the_image():
    bus, _ = fake_service(mode="window", window_ms=10)
    feed_30hz_camera_10hz_lidar(bus)
    frames = bus.published[keys.frame("r1", "c0")]
    assert len(frames) >= 25
    for f in frames:
        t = f.cloud.point_times_ns()
        stamp = f.image.header.stamp_ns
        assert f.mode == "window" and len(t) > 0
        assert t.min() >= stamp - 10 * MS and t.max() <= stamp + 10 * MS
        assert f.interval_ns == 0 and f.instant_ns == stamp  # no camera offset here
        assert f.complete is not None


def test_malformed_and_refused_input_is_counted_and_nothing_is_lost():
    bus, svc = fake_service(mode="window", window_ms=10)
    bus.put(keys.cloud("r1", "l0"), cloud(100, seq=1))
    bus.inject(keys.cloud("r1", "l0"), b"\x93garbage", encoding_of(PointCloud))
    bus.put(keys.cloud("r1", "l0"), cloud(0, seq=0))  # older than the held frame: refused, named
    bus.put(keys.image("r1", "c0"), image(150, seq=3))
    c = svc.stats.counters()
    assert c["cloud.malformed"] == 1 and c["rejected.cloud"] == 1
    frames = bus.published[keys.frame("r1", "c0")]
    assert len(frames) == 1 and frames[0].image.header.seq == 3  # the good frame was kept


def test_core_rejects_a_bad_stamp_with_a_named_error():
    core = FrameSync(SyncParams())
    img = image(0)
    img.header.stamp_ns = 1.5  # pydantic does not re-validate on assignment
    with pytest.raises(SyncFrameError, match="image seq=0"):
        core.add_image(img)
    assert core.add_image(image(0)) == []  # and the core is still usable


def test_sync_process_over_real_zenoh(tmp_path):
    port = free_port()
    env = peer_env(listen_port=port, CABBAGE_ROBOT="zr", CABBAGE_CAM="c0", CABBAGE_LIDAR="l0",
                   CABBAGE_STATUS_PERIOD_S="0.3", CABBAGE_MAX_INTERVAL_MS="50")
    log = tmp_path / "sync.log"
    proc = spawn(["-m", "services.sync"], env, log)
    got = []
    try:
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus:
            assert wait_for(lambda: bus.alive(keys.alive("zr", "sync", "0"), 0.5), 20), log.read_text()
            bus.subscribe(keys.frame("zr", "c0"), SyncedFrame, got.append, mode="fifo", depth=64)
            img_pub = bus.publisher(keys.image("zr", "c0"), Image)
            cloud_pub = bus.publisher(keys.cloud("zr", "l0"), PointCloud)
            time.sleep(0.5)  # let the subscription reach the service's session
            for k in range(8):
                img_pub.put(image(k * 100 + 52, seq=k))
                time.sleep(0.01)
                cloud_pub.put(cloud(k * 100, seq=k))
                time.sleep(0.03)
            assert wait_for(lambda: len(got) >= 6, 10), log.read_text()
            status = bus.get(keys.status("zr", "sync", "0"), Status, timeout=2.0)
            assert status and status[0][1].counters["frames"] >= 6
            rc, took = terminate(proc)
            assert rc == 0 and took < 1.5
    finally:
        if proc.poll() is None:
            proc.kill()
    for f in got:
        assert f.image.header.seq == int(f.cloud.xyz[0, 0])
        assert f.interval_ns == 2 * MS


def headless(t_ms, head_ms, seq=0, n=100, period_ms=100):
    """cloud(t_ms) whose first ``head_ms`` had no returns: stamped at its first kept point."""
    c = cloud(t_ms, seq, n, period_ms)
    keep = c.t_offset_ns >= head_ms * MS
    first = int(c.t_offset_ns[keep].min())
    return PointCloud(header=Header(stamp_ns=c.header.stamp_ns + first, frame_id="livox", seq=seq),
                      device_stamp_ns=c.device_stamp_ns + first, period_ns=c.period_ns, xyz=c.xyz[keep],
                      reflectivity=c.reflectivity[keep], tag=c.tag[keep],
                      t_offset_ns=(c.t_offset_ns[keep] - first).astype(np.uint32))


def test_nearest_matches_the_frame_centre_on_the_grid_not_first_point_plus_half_a_period():
    c = headless(100, 30, seq=1)  # frame [100, 200) ms, first return at 130 ms
    assert c.header.stamp_ns == T0 + 130 * MS
    assert FrameSync(SyncParams()).cloud_stamp(c) == T0 + 150 * MS
    assert FrameSync(SyncParams(cloud_stamp="start")).cloud_stamp(c) == T0 + 100 * MS
    # Without the grid, the documented fallback: first kept point + period/2 (30 ms late here).
    assert FrameSync(SyncParams(frames_on_grid=False)).cloud_stamp(c) == T0 + 180 * MS
    # Points reaching past the grid slot (a source not on the grid): the fallback too.
    off = cloud(130, seq=2)
    assert FrameSync(SyncParams()).cloud_stamp(off) == T0 + 180 * MS
    # The pairing follows: an image at 150 ms pairs with interval 0, not -30 ms.
    core = FrameSync(SyncParams(max_interval_ns=50 * MS))
    frames = core.add_cloud(c) + core.add_image(image(150, seq=1)) + core.add_cloud(cloud(200, seq=2))
    assert [f.interval_ns for f in frames] == [0]


def test_window_counters_show_a_lost_frame():
    bus, svc = fake_service(mode="window", window_ms=20)
    bus.put(keys.cloud("r1", "l0"), cloud(0, seq=0))
    bus.put(keys.image("r1", "c0"), image(195, seq=1))  # 175..215 ms
    bus.put(keys.cloud("r1", "l0"), cloud(200, seq=2))  # [100, 200) lost on the way
    frames = bus.published[keys.frame("r1", "c0")]
    assert len(frames) == 1 and frames[0].cloud.point_times_ns().min() >= T0 + 200 * MS
    assert frames[0].complete is False  # and fusion is told so
    c = svc.stats.counters()
    assert c["window.gap"] == c["window.incomplete"] == c["window.cloud_gaps"] == 1


def test_nearest_mode_pairs_a_cloud_offered_twice_once():
    """Each cloud delivered twice (two paths, a re-publish): paired with one image, not two."""
    from collections import Counter

    fs = FrameSync(SyncParams())
    out = []
    for k in range(10):
        for j in range(3):  # a 30 Hz camera
            out += fs.add_image(image(k * 100 + j * 33 + 10, seq=3 * k + j))
        out += fs.add_cloud(cloud(k * 100, seq=k)) + fs.add_cloud(cloud(k * 100, seq=k))
    used = Counter(f.cloud.header.seq for f in out)
    assert len(used) >= 8 and max(used.values()) == 1, used
    assert fs.counters()["duplicate.cloud"] == 10
