"""The --from-key paths: views, clouds and synced frames taken from the bus. Logic on the fake bus;
the CLI once over a real Zenoh session in another process."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from services.calib.errors import CalibInputError
from services.calib.intrinsics import Board
from services.calib.live import accumulate_cloud, collect_views, latest_frame
from services.fusion.calib_io import (
    LIDAR_TO_OPTICAL,
    CameraInfo,
    Extrinsic,
    write_camera_info,
    write_extrinsic,
)
from shared import keys
from shared.fakebus import FakeBus
from shared.schemas import Header, Image, PointCloud, SyncedFrame
from tests.calib.boards import centred_pose, render_board


def _cloud(xyz: np.ndarray, seq: int = 0) -> PointCloud:
    n = len(xyz)
    return PointCloud(header=Header(stamp_ns=time.time_ns(), frame_id="lidar0", seq=seq), device_stamp_ns=0,
                      xyz=xyz.astype(np.float32), reflectivity=np.zeros(n, np.uint8), tag=np.zeros(n, np.uint8),
                      t_offset_ns=np.zeros(n, np.uint32))


def _publish_in_thread(fn, period_s: float, stop: threading.Event) -> threading.Thread:
    def run():
        k = 0
        while not stop.is_set():
            fn(k)
            k += 1
            time.sleep(period_s)
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_collect_views_keeps_new_views_and_skips_bad_frames():
    board = Board(8, 6, 0.03)
    poses = [centred_pose(board, 0.45), centred_pose(board, 0.45), centred_pose(board, 0.5, 0.4, 0.0, (0.05, 0.0)),
             centred_pose(board, 0.5, -0.3, 0.3, (-0.04, 0.02))]
    frames = [render_board(board, *p, seed=i) for i, p in enumerate(poses)] + [np.full((480, 640), 90, np.uint8)]
    key = keys.image("r1", "cam0")
    subscribed = threading.Event()

    class Bus(FakeBus):
        def subscribe(self, *a, **kw):
            sub = super().subscribe(*a, **kw)
            subscribed.set()
            return sub

    with Bus() as bus:  # synchronous delivery: no frame is skipped, so the counts are exact
        stop = threading.Event()

        def pub(k):
            subscribed.wait(10)  # frames before the subscription would be lost, as on a real bus
            if k == 2:
                bus.inject(key, b"\x93garbage", "application/msgpack;cabbage.Image.v1")
            hdr = Header(stamp_ns=time.time_ns(), frame_id="cam0", seq=k)
            bus.put(key, Image.from_bgr(frames[k % len(frames)], hdr, encoding="mono8"))

        th = _publish_in_thread(pub, 0.02, stop)
        col = collect_views(bus, key, board, views=3, timeout_s=20)
        stop.set()
        th.join()
        assert len(col.views) == 3
        assert [v.name for v in col.views] == ["frame-0", "frame-2", "frame-3"]
        assert col.repeated == 1  # the second, identical pose added nothing
        assert col.frames == 4 and not col.rejected
        assert bus.stats.get("calib_image.malformed") == 1


def test_accumulate_cloud_counts_every_frame():
    key = keys.cloud("r1", "lidar0")
    with FakeBus(threaded=True) as bus:
        stop = threading.Event()
        th = _publish_in_thread(lambda k: bus.put(key, _cloud(np.full((100, 3), 1.0 + k), k)), 0.01, stop)
        acc = accumulate_cloud(bus, key, seconds=0.5)
        stop.set()
        th.join()
    assert acc.frames >= 3 and acc.n_points == 100 * acc.frames


def test_no_cloud_is_a_named_error():
    with FakeBus(threaded=True) as bus, pytest.raises(CalibInputError, match="no point cloud within") as info:
        accumulate_cloud(bus, keys.cloud("r1", "lidar0"), seconds=0.2, timeout_s=0.3)
    assert info.value.source == keys.cloud("r1", "lidar0")


def _frame(seq: int) -> SyncedFrame:
    img = np.full((100, 200, 3), 60, np.uint8)
    hdr = Header(stamp_ns=time.time_ns(), frame_id="cam0", seq=seq, sync_id=seq)
    xyz = np.array([[2.0, 0.0, 0.0], [3.0, 0.3, 0.1]], np.float32)
    return SyncedFrame(header=hdr, image=Image.from_bgr(img, hdr, encoding="bgr8"), cloud=_cloud(xyz, seq),
                       interval_ns=0)


def test_latest_frame_from_fake_bus():
    key = keys.frame("r1", "cam0")
    with FakeBus(threaded=True) as bus:
        stop = threading.Event()
        th = _publish_in_thread(lambda k: bus.put(key, _frame(k)), 0.02, stop)
        img, xyz = latest_frame(bus, key, timeout_s=5)
        stop.set()
        th.join()
    assert img.shape == (100, 200, 3) and xyz.shape == (2, 3)


def test_cli_check_from_live_sync_stream_over_zenoh(tmp_path):
    """`cabbage calib check --from-key` in its own process, fed over a real Zenoh session."""
    from shared.bus import ZenohBus
    from shared.testing import REPO, free_port, peer_env, peer_settings

    cam = CameraInfo(200, 100, np.array([[100.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]]), np.zeros(5))
    write_camera_info(tmp_path / "camera.yaml", cam)
    write_extrinsic(tmp_path / "ext.yaml", Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3)))
    port = free_port()
    key = keys.frame("r7", "cam0")
    with ZenohBus.open(peer_settings(listen_port=port)) as bus:
        pub = bus.publisher(key, SyncedFrame)
        stop = threading.Event()
        th = _publish_in_thread(lambda k: pub.put(_frame(k)), 0.1, stop)
        try:
            out = tmp_path / "check.png"
            proc = subprocess.run(
                [sys.executable, "-m", "shared.cli", "calib", "check", "--from-key", "--robot", "r7", "--cam", "cam0",
                 "--camera", str(tmp_path / "camera.yaml"), "--extrinsic", str(tmp_path / "ext.yaml"),
                 "--out", str(out), "--timeout", "20"],
                cwd=REPO, env=peer_env(connect_ports=(port,)), capture_output=True, text=True, timeout=60,
                check=False)
        finally:
            stop.set()
            th.join()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    img = cv2.imread(str(out))
    assert img.shape == (100, 200, 3)
    assert (img[50, 100] != 60).any()  # the point on the optical axis was drawn


def test_cli_intrinsics_from_live_camera_over_zenoh(tmp_path):
    """`cabbage calib intrinsics --from-key` in its own process, views streamed as JPEG over Zenoh."""
    from services.fusion.calib_io import read_camera_info
    from shared.bus import ZenohBus
    from shared.testing import REPO, free_port, peer_env, peer_settings
    from tests.calib.boards import K_TRUE, view_set

    board = Board(8, 6, 0.03)
    frames = view_set(board)
    port = free_port()
    key = keys.image("r8", "cam0")
    with ZenohBus.open(peer_settings(listen_port=port)) as bus:
        pub = bus.publisher(key, Image)
        stop = threading.Event()

        def send(k):
            hdr = Header(stamp_ns=time.time_ns(), frame_id="cam0", seq=k)
            pub.put(Image.from_bgr(frames[k % len(frames)], hdr, encoding="jpeg", quality=95))

        th = _publish_in_thread(send, 0.1, stop)
        try:
            out = tmp_path / "camera.yaml"
            proc = subprocess.run(
                [sys.executable, "-m", "shared.cli", "calib", "intrinsics", "--from-key", "--robot", "r8",
                 "--cam", "cam0", "--board", "8x6", "--square", "0.03", "--views", "5", "--timeout", "60",
                 "--out", str(out)],
                cwd=REPO, env=peer_env(connect_ports=(port,)), capture_output=True, text=True, timeout=120,
                check=False)
        finally:
            stop.set()
            th.join()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # five views unless a loaded machine ran out of time first; three are the least calibrate takes
    kept = int(re.search(r"(\d+) kept", proc.stdout).group(1))
    assert 3 <= kept <= 5, proc.stdout
    ci = read_camera_info(out)
    assert abs(ci.fx - K_TRUE[0, 0]) < 6 and abs(ci.cx - K_TRUE[0, 2]) < 6


@pytest.mark.slow
def test_cli_extrinsics_from_live_keys_over_zenoh(tmp_path, sim_data):
    """`cabbage calib extrinsics --from-key`: the simulator's 10 s of still rosette streamed as the
    Mid-40 would, 10,000-point frames at 10 Hz, and its camera frame, over Zenoh, into the command
    in another process holding 10 s; the result meets the spec. (Streamed ten times faster, the
    10 s went round 2.6 times in a 3 s hold: the same points over again look like a denser cloud,
    the edge cells shrink to match, and the fit's confidence fell to 0.19, under the 0.3 the
    command asks before writing.)"""
    from services.calib.extrinsics import rotation_angle_deg
    from services.fusion.calib_io import read_extrinsic
    from shared.bus import ZenohBus
    from shared.testing import REPO, free_port, peer_env, peer_settings

    d = sim_data
    write_camera_info(tmp_path / "camera.yaml", d.camera)
    write_extrinsic(tmp_path / "init.yaml", d.init)
    frames = np.array_split(d.xyz, 100)  # 10,000 points a frame, as the Mid-40 at 10 Hz
    port = free_port()
    with ZenohBus.open(peer_settings(listen_port=port)) as bus:
        cpub = bus.publisher(keys.cloud("r9", "lidar0"), PointCloud)
        ipub = bus.publisher(keys.image("r9", "cam0"), Image)
        stop = threading.Event()

        def send(k):
            cpub.put(_cloud(frames[k % len(frames)], k))
            if k % 10 == 0:
                ipub.put(Image.from_bgr(d.image, Header(stamp_ns=time.time_ns(), frame_id="cam0", seq=k)))

        th = _publish_in_thread(send, 0.1, stop)
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "shared.cli", "calib", "extrinsics", "--from-key", "--robot", "r9",
                 "--lidar", "lidar0", "--cam", "cam0", "--seconds", "10", "--camera", str(tmp_path / "camera.yaml"),
                 "--init", str(tmp_path / "init.yaml"), "--out", str(tmp_path / "ext.yaml")],
                cwd=REPO, env=peer_env(connect_ports=(port,)), capture_output=True, text=True, timeout=240,
                check=False)
        finally:
            stop.set()
            th.join()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    est = read_extrinsic(tmp_path / "ext.yaml")
    assert rotation_angle_deg(est.R @ d.truth.R.T) < 0.2, proc.stdout
    assert np.linalg.norm(est.t - d.truth.t) < 0.02, proc.stdout
