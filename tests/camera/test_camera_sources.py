"""Camera sources on real files: a video written with cv2.VideoWriter and a folder of images."""

import time

import cv2
import numpy as np
import pytest

from services.camera.sources import (
    Frame,
    FrameSource,
    ImageFolderSource,
    OpenCVSource,
    Pacer,
    ReopeningSource,
    SourceOpenError,
    SourceReadError,
    SourceURLError,
    open_source,
)

W, H = 160, 120


def pattern(i):
    """A frame whose mean brightness encodes its index (survives MJPG compression)."""
    img = np.full((H, W, 3), 20 + 10 * i, np.uint8)
    cv2.putText(img, str(i), (10, 80), cv2.FONT_HERSHEY_SIMPLEX, 2, (255, 255, 255), 3)
    return img


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (W, H))
    assert vw.isOpened()
    for i in range(8):
        vw.write(pattern(i))
    vw.release()
    return path


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(4):
        cv2.imwrite(str(d / f"f{i:03d}.png"), pattern(i))
    (d / "notes.txt").write_text("not an image")
    return d


def test_video_file_reads_every_frame_in_order_paced(video):
    src = open_source(str(video))
    assert isinstance(src, OpenCVSource) and isinstance(src, FrameSource) and not src.live
    assert src.fps == pytest.approx(50.0)
    frames = []
    while (f := src.read()) is not None:
        frames.append(f)
    src.close()
    assert [f.index for f in frames] == list(range(8))
    assert all(f.bgr.shape == (H, W, 3) and f.bgr.dtype == np.uint8 for f in frames)
    # Brightness order proves the frames are the written ones, in order.
    means = [float(np.median(f.bgr)) for f in frames]
    assert means == sorted(means) and abs(means[0] - 20) < 6 and abs(means[-1] - 90) < 6
    gaps = np.diff([f.stamp_ns for f in frames]) / 1e6
    assert np.all(gaps > 15)  # paced at 50 fps (20 ms slots), not as fast as decoding


def test_video_file_url_params_and_loop(video):
    src = open_source(f"file:{video}?fps=1000&loop=1")
    got = [src.read() for _ in range(12)]
    src.close()
    assert all(f is not None for f in got)
    assert [f.index for f in got] == list(range(12))
    assert float(np.median(got[8].bgr)) < float(np.median(got[7].bgr))  # started over


def test_folder_source_sorted_at_rate_skips_non_images(folder):
    src = open_source(f"folder:{folder}?fps=100")
    assert isinstance(src, ImageFolderSource) and len(src.files) == 4
    frames = [src.read() for _ in range(4)]
    assert src.read() is None
    means = [float(np.median(f.bgr)) for f in frames]
    np.testing.assert_allclose(means, [20, 30, 40, 50], atol=1)  # PNG is lossless
    gaps = np.diff([f.stamp_ns for f in frames]) / 1e6
    assert np.all(gaps > 8)


def test_folder_unreadable_file_is_counted_not_fatal(folder):
    (folder / "f001.png").write_bytes(b"\x89PNG broken")
    src = open_source(str(folder) + "?fps=200&loop=1")
    frames = [src.read() for _ in range(6)]
    assert src.unreadable >= 1
    assert [round(float(np.median(f.bgr))) for f in frames[:3]] == [20, 40, 50]


def test_bad_urls_are_named():
    with pytest.raises(SourceURLError, match="not a number"):
        open_source("folder:/tmp?fps=fast")
    with pytest.raises(SourceURLError, match="not a device index"):
        open_source("/no/such/thing.xyz")
    with pytest.raises(SourceOpenError, match="is not a file"):
        open_source("/no/such/clip.mp4")
    with pytest.raises(SourceOpenError, match="could not open"):
        open_source("/dev/video97")
    with pytest.raises(SourceURLError):
        open_source("  ")


def test_reopening_source_backs_off_until_the_file_appears(tmp_path, video):
    target = tmp_path / "later.avi"
    sleeps = []

    def sleep(s):  # the third retry finds the file in place
        sleeps.append(s)
        if len(sleeps) == 3:
            target.write_bytes(video.read_bytes())

    src = ReopeningSource(lambda: open_source(f"{target}?fps=1000"), str(target), backoff_s=0.1,
                          max_backoff_s=0.3, sleep=sleep)
    f = src.read()
    assert f is not None and f.index == 0
    assert sleeps == [0.1, 0.2, 0.3]
    assert src.failures == 3 and src.opens == 1 and "is not a file" in src.last_error
    src.close()


class _Unplugged:
    """A live source that fails after ``n`` frames: the device being pulled out."""

    live = True

    def __init__(self, url, n):
        self.url, self.n, self.i = url, n, 0

    def read(self):
        if self.i >= self.n:
            raise SourceReadError(self.url, "device gone")
        self.i += 1
        return Frame(np.zeros((2, 2, 3), np.uint8), time.time_ns(), self.i - 1)

    def close(self):
        pass


def test_reopening_source_recovers_after_read_failure():
    opened = []

    def opener():
        opened.append(1)
        return _Unplugged("dev", 2)

    src = ReopeningSource(opener, "dev", backoff_s=0.01, sleep=lambda s: None)
    idx = [src.read().index for _ in range(5)]
    assert idx == [0, 1, 0, 1, 0] and len(opened) == 3 and src.failures == 2


def test_reopening_source_stops_when_asked():
    stop = []
    src = ReopeningSource(lambda: open_source("/dev/video97"), "/dev/video97", backoff_s=0.01,
                          sleep=lambda s: stop.append(s), should_stop=lambda: len(stop) >= 2)
    assert src.read() is None and src.failures == 2


def test_pacer_counts_late_and_does_not_burst():
    now = [0]
    p = Pacer(10.0, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + int(s * 1e9)))
    slots = [p.wait() for _ in range(3)]
    assert slots == [0, 100_000_000, 200_000_000]
    now[0] += 500_000_000  # the consumer stalled for half a second
    s = p.wait()
    assert p.late == 1 and s == now[0]
    assert p.wait() == s + 100_000_000


def test_a_pacer_read_after_its_slot_stamps_the_release_not_the_slot():
    """A reader taking 120 ms a frame at 10 fps: the frames came out at 0, 120, 240 ... ms stamped
    0, 100, 200 ... (up to a period before they were handed over, and 10 Hz claimed at 8.3)."""
    now = [0]
    p = Pacer(10.0, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + int(s * 1e9)))
    stamps, released = [], []
    for _ in range(6):
        stamps.append(p.wait())
        released.append(now[0])
        now[0] += 120_000_000  # the read
    assert all(s >= r for s, r in zip(stamps, released)) and stamps == released


SMALL_FIELD = {"field": {"rows": 1, "length_m": 4.0, "weeds_per_m2": 1.0, "clods_per_m2": 2.0}}


@pytest.fixture(scope="module")
def sim_yaml(tmp_path_factory):
    import yaml

    p = tmp_path_factory.mktemp("sim") / "small.yaml"
    p.write_text(yaml.safe_dump(SMALL_FIELD))
    return p


def test_sim_url_renders_the_field_on_the_host_clock(sim_yaml):
    src = open_source(f"sim://field?fps=20&scale=0.2&config={sim_yaml}")
    assert isinstance(src, FrameSource) and not src.live
    frames = [src.read() for _ in range(3)]
    src.close()
    assert all(f.bgr.shape == (248, 325, 3) and f.bgr.dtype == np.uint8 for f in frames)
    assert [f.index for f in frames] == [0, 1, 2]
    stamps = np.array([f.stamp_ns for f in frames])
    assert np.all(stamps % 50_000_000 == 0)  # on the 20 fps grid of host time, as the truth is
    assert np.all(np.diff(stamps) >= 50_000_000)
    assert not np.array_equal(frames[0].bgr, frames[2].bgr)  # the robot moved


def test_sim_url_errors_are_named(sim_yaml):
    with pytest.raises(SourceURLError, match="unknown parameters"):
        open_source("sim://field?colour=red")
    with pytest.raises(SourceURLError, match="fps"):
        open_source("sim://field?fps=quick")
    with pytest.raises(SourceURLError, match="no/such.yaml"):
        open_source("sim://field?config=/no/such.yaml")


@pytest.fixture
def http_video(video):
    """The test clip served over HTTP on 127.0.0.1, as a network camera would stream it."""
    import functools
    import http.server
    import socketserver
    import threading

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    srv = socketserver.TCPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(video.parent)))
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}/{video.name}"
    srv.shutdown()
    srv.server_close()


def test_http_stream_is_live_and_reopened_when_it_breaks(http_video):
    src = open_source(http_video)
    assert isinstance(src, OpenCVSource) and src.live
    frames = [src.read() for _ in range(8)]
    assert [f.index for f in frames] == list(range(8))
    with pytest.raises(SourceReadError, match="no frame after 8"):
        src.read()  # the stream ended: for a live source that is a failure, not an end
    src.close()
    wrapped = ReopeningSource(lambda: open_source(http_video), http_video, backoff_s=0.01, sleep=lambda s: None)
    idx = [wrapped.read().index for _ in range(10)]
    wrapped.close()
    assert idx == [0, 1, 2, 3, 4, 5, 6, 7, 0, 1] and wrapped.failures == 1 and wrapped.opens == 2


def test_gstreamer_pipeline_needs_gstreamer_support():
    from services.camera.sources import _has_gstreamer

    if _has_gstreamer():
        pytest.skip("this OpenCV has GStreamer; the failure path is not reachable")
    with pytest.raises(SourceOpenError, match="no GStreamer support"):
        open_source("gst:videotestsrc ! videoconvert ! appsink")


@pytest.mark.parametrize("url, shown", [
    ("rtsp://admin:s3cr:et@10.0.0.5:554/stream1", "rtsp://admin:***@10.0.0.5:554/stream1"),
    ("http://a:b@cam/d?x=1@2", "http://a:***@cam/d?x=1@2"),
    ("rtsp://user@cam/s", "rtsp://user@cam/s"),  # no password to hide
    ("rtsp://10.0.0.5/s", "rtsp://10.0.0.5/s"),
    ("device:0?width=1624", "device:0?width=1624"),
])
def test_a_stream_login_is_not_logged(url, shown):
    from services.camera.sources import redacted

    assert redacted(url) == shown
