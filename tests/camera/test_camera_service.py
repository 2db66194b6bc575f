"""The camera service's logic on the fake bus, and the real process over real Zenoh."""

import signal
import time

import cv2
import numpy as np
import pytest

from services.camera.service import CameraSettings, RateLimiter, main, make_image
from services.camera.sources import Frame, ReopeningSource, SourceOpenError, SourceReadError
from shared import keys
from shared.bus import ZenohBus
from shared.fakebus import FakeBus
from shared.schemas import Image, Status
from shared.service import Service, wait_for
from shared.testing import free_port, peer_env, peer_settings, spawn


class ListSource:
    """A finite in-memory source that delivers its frames as fast as they are read."""

    live = False
    url = "list:"

    def __init__(self, frames):
        self.frames, self.i = frames, 0

    def read(self):
        if self.i >= len(self.frames):
            return None
        self.i += 1
        return Frame(self.frames[self.i - 1], time.time_ns(), self.i - 1)

    def close(self):
        pass


def run_camera(source=None, **kw):
    if isinstance(source, str):
        kw["source"], source = source, None
    st = CameraSettings(robot="r1", cam="c0", **kw)
    bus = FakeBus()
    svc = Service("camera", st, bus)
    main(svc, source=source)
    assert wait_for(lambda: svc.stopping, 20)
    svc._shutdown()
    return bus.published[keys.image("r1", "c0")], svc.stats.counters(), svc.stats.latencies()


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(5):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, :, 1] = 40 * i
        cv2.imwrite(str(d / f"{i}.png"), img)
    return d


def test_folder_to_jpeg_images_with_offset_and_sequence(folder):
    imgs, c, lat = run_camera(source=f"folder:{folder}?fps=50", stamp_offset_ms=12.5, jpeg_quality=95)
    assert [m.header.seq for m in imgs] == list(range(5))
    assert all(m.encoding == "jpeg" and (m.width, m.height) == (64, 48) for m in imgs)
    greens = [float(np.median(m.to_bgr()[:, :, 1])) for m in imgs]
    np.testing.assert_allclose(greens, [0, 40, 80, 120, 160], atol=3)
    assert c["frames.captured"] == 5 and c["image.published"] == 5
    assert "encode" in lat and "capture_to_publish" in lat
    # stamps keep the 50 fps pacing (20 ms) after the constant offset
    gaps = np.diff([m.header.stamp_ns for m in imgs]) / 1e6
    assert np.all(gaps > 15) and 18 <= np.median(gaps) <= 25, gaps


def test_make_image_applies_offset_and_raw_encoding():
    bgr = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    st = CameraSettings(encoding="bgr8", stamp_offset_ms=7.0, frame_id="cam_optical")
    msg = make_image(Frame(bgr, 1_000_000_000, 0), 9, st)
    assert msg.header.stamp_ns == 993_000_000 and msg.header.seq == 9 and msg.header.frame_id == "cam_optical"
    np.testing.assert_array_equal(msg.to_bgr(), bgr)


def test_slow_encoder_drops_are_counted_and_every_frame_accounted_for():
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (1240, 1624, 3), dtype=np.uint8) for _ in range(3)] * 10
    imgs, c, _ = run_camera(source=ListSource(frames), encoding="jpeg")
    assert c["frames.captured"] == 30
    assert c.get("frames.dropped", 0) > 0  # capture outruns a 1624x1240 JPEG encoder
    assert c["frames.captured"] == c["image.published"] + c["frames.dropped"]
    assert len(imgs) == c["image.published"]


def test_rate_limit():
    lim = RateLimiter(10.0)
    stamps = np.arange(0, 1_000_000_000, 25_000_000)  # 40 fps for one second
    assert sum(lim.allow(int(s)) for s in stamps) == 10
    assert all(RateLimiter(0).allow(int(s)) for s in stamps)


@pytest.mark.parametrize("camera_fps", [12, 15, 25, 30, 10])
def test_rate_limit_holds_the_rate_for_cameras_between_it_and_twice_it(camera_fps):
    # a minimum gap gave 6.0 / 7.5 / 8.4 fps for 12 / 15 / 25 fps cameras under a 10 fps limit
    rng = np.random.default_rng(camera_fps)
    stamps = np.arange(10 * camera_fps) * (1e9 / camera_fps) + rng.normal(0, 1e6, 10 * camera_fps)  # 1 ms jitter
    lim = RateLimiter(10.0)
    kept = np.array([s for s in stamps.astype(np.int64) if lim.allow(int(s))])
    assert abs(len(kept) - 100) <= 1, len(kept)
    assert np.diff(kept).min() > 0.5e8  # no bursts: never two frames within half a period


def test_rate_limit_restarts_after_a_gap_without_a_burst():
    lim = RateLimiter(10.0)
    assert lim.allow(0) and lim.allow(100_000_000)
    assert lim.allow(2_000_000_000)  # 1.9 s of nothing (a camera that stalled)
    assert not lim.allow(2_040_000_000) and lim.allow(2_100_000_000)


def test_bad_source_fails_at_start_with_its_reason():
    st = CameraSettings(source="/no/such/clip.mp4")
    svc = Service("camera", st, FakeBus())
    with pytest.raises(SourceOpenError, match="is not a file"):
        main(svc)


def test_camera_process_over_real_zenoh(tmp_path):
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (320, 240))
    for i in range(20):
        vw.write(np.full((240, 320, 3), 10 * i, np.uint8))
    vw.release()
    port = free_port()
    env = peer_env(listen_port=port, CABBAGE_ROBOT="zr", CABBAGE_CAM="c0", CABBAGE_SOURCE=str(path),
                   CABBAGE_LOOP="true", CABBAGE_STATUS_PERIOD_S="0.3")
    log = tmp_path / "camera.log"
    proc = spawn(["-m", "services.camera"], env, log)
    got = []
    try:
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus:
            bus.subscribe(keys.image("zr", "c0"), Image, got.append, mode="fifo", depth=128)
            assert wait_for(lambda: len(got) >= 15, 20), log.read_text()
            status = bus.get(keys.status("zr", "camera", "0"), Status, timeout=2.0)
            assert status, log.read_text()
            st = status[0][1]
            assert st.counters["frames.captured"] >= 15 and "encode" in st.latency_ms
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=5) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    seqs = [m.header.seq for m in got]
    assert seqs == sorted(seqs)
    assert all((m.width, m.height, m.encoding) == (320, 240, "jpeg") for m in got)
    gaps = np.diff([m.header.stamp_ns for m in got]) / 1e6
    assert np.median(gaps) == pytest.approx(40, abs=8)  # the file's own 25 fps


class _Pluggable:
    """A live source that fails after two frames, except the last one opened, which just ends."""

    live = True

    def __init__(self, url, final):
        self.url, self.final, self.i = url, final, 0

    def read(self):
        if self.i >= 2:
            if self.final:
                return None
            raise SourceReadError(self.url, "device unplugged")
        self.i += 1
        return Frame(np.full((8, 8, 3), self.i, np.uint8), time.time_ns(), self.i - 1)

    def close(self):
        pass


def test_a_finite_source_that_breaks_ends_the_service_as_a_failure():
    class Breaks(ListSource):
        def read(self):
            if self.i >= 2:
                raise SourceReadError(self.url, "no file in the folder decodes as an image")
            return super().read()

    for stop_at_end in (True, False):
        svc = Service("camera", CameraSettings(encoding="bgr8", stop_at_end=stop_at_end), FakeBus())
        main(svc, source=Breaks([np.zeros((8, 8, 3), np.uint8)] * 5))
        assert svc.stop_event.wait(5)  # it stops even when told to stay up at a source's end
        svc._shutdown()
        assert "decodes as an image" in svc.failed_workers["camera-capture"]
        assert svc.stats.get("source.failures") == 1


def test_simulator_slots_it_could_not_keep_are_counted_behind_schedule():
    from services.camera.sources import open_source

    url = "sim://field?fps=100&scale=0.25"  # faster than this machine renders
    svc = Service("camera", CameraSettings(robot="r1", cam="c0", source=url, encoding="bgr8"), FakeBus())
    src = open_source(url)
    main(svc, source=src)
    assert wait_for(lambda: src.skipped > 0, 10)
    svc.stop()
    svc._shutdown()
    assert svc.stats.get("frames.behind_schedule") == src.skipped


def test_device_that_disappears_is_reopened_and_counted():
    opened = []

    def opener():
        opened.append(1)
        return _Pluggable("dev:0", final=len(opened) == 3)

    src = ReopeningSource(opener, "dev:0", backoff_s=0.01, max_backoff_s=0.02)
    imgs, c, _ = run_camera(source=src, encoding="bgr8")
    assert len(opened) == 3
    assert c["source.reopens"] == 2 and c["source.failures"] == 2
    assert c["frames.captured"] == 6 and len(imgs) + c.get("frames.dropped", 0) == 6


def test_absent_device_is_waited_for_and_stop_is_not_held_up_by_backoff():
    st = CameraSettings(robot="r1", cam="c0", source="/dev/video97", backoff_s=0.05, max_backoff_s=5.0)
    bus = FakeBus()
    svc = Service("camera", st, bus)
    main(svc)  # a live source that is not there yet does not fail the start
    assert wait_for(lambda: svc.stats.get("source.failures") >= 3, 10)
    assert svc.status().info["failures"] >= 3 and "could not open" in svc.status().info["last_error"]
    time.sleep(0.3)  # now inside a backoff of >= 0.4 s
    t0 = time.monotonic()
    svc.stop()
    svc._shutdown()
    assert time.monotonic() - t0 < 1.0
    assert not bus.published[keys.image("r1", "c0")]
