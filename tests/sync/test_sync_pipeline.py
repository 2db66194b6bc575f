"""Camera (simulator source) and sync as two real processes over real Zenoh, clouds from this test.

The clouds are stamped on the host clock at 10 Hz as the LiDAR service stamps them; every synced
frame must pair a rendered image with the cloud whose centre is nearest under the policy, within
the 50 ms max interval.
"""

import threading
import time

import numpy as np
import yaml

from shared import keys
from shared.bus import ZenohBus
from shared.schemas import Header, PointCloud, Status, SyncedFrame
from shared.service import wait_for
from shared.testing import free_port, peer_env, peer_settings, spawn

MS = 1_000_000


def host_cloud(start_ns, seq, n=200):
    off = (np.arange(n, dtype=np.int64) * 100 * MS // n).astype(np.uint32)
    return PointCloud(header=Header(stamp_ns=start_ns, frame_id="livox", seq=seq), device_stamp_ns=seq * 100 * MS,
                      time_mode="host", xyz=np.ones((n, 3), np.float32), reflectivity=np.zeros(n, np.uint8),
                      tag=np.zeros(n, np.uint8), t_offset_ns=off)


def test_camera_and_sync_processes(tmp_path):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump({"field": {"rows": 1, "length_m": 4.0, "weeds_per_m2": 1.0, "clods_per_m2": 2.0}}))
    cam_port, sync_port = free_port(), free_port()
    common = {"CABBAGE_ROBOT": "pipe", "CABBAGE_CAM": "c0", "CABBAGE_STATUS_PERIOD_S": "0.5"}
    cam = spawn(["-m", "services.camera"], peer_env(
        listen_port=cam_port, CABBAGE_SOURCE=f"sim://field?fps=10&scale=0.2&config={cfg}", **common),
        tmp_path / "camera.log")
    sync = spawn(["-m", "services.sync"], peer_env(
        listen_port=sync_port, connect_ports=(cam_port,), CABBAGE_LIDAR="l0", **common), tmp_path / "sync.log")
    got: list[SyncedFrame] = []
    stop = threading.Event()

    def logs():
        return (tmp_path / "camera.log").read_text() + (tmp_path / "sync.log").read_text()

    try:
        with ZenohBus.open(peer_settings(connect_ports=(cam_port, sync_port))) as bus:
            bus.subscribe(keys.frame("pipe", "c0"), SyncedFrame, got.append, mode="fifo", depth=64)
            pub = bus.publisher(keys.cloud("pipe", "l0"), PointCloud)
            assert wait_for(lambda: len(bus.alive(keys.all_alive("pipe"), 0.5)) == 2, 30), logs()

            def lidar():
                seq = 0
                start = time.time_ns()
                while not stop.is_set():
                    end = start + 100 * MS
                    time.sleep(max(0.0, (end - time.time_ns()) / 1e9) + 0.005)  # sent once the frame is over
                    pub.put(host_cloud(start, seq))
                    start, seq = end, seq + 1

            t = threading.Thread(target=lidar, daemon=True)
            t.start()
            assert wait_for(lambda: len(got) >= 8, 30), logs()
            status = dict(bus.get(keys.status("pipe", "sync", "0"), Status))
            stop.set()
            t.join(2)
    finally:
        for p in (cam, sync):
            p.terminate()
        for p in (cam, sync):
            p.wait(timeout=5)
    assert cam.returncode == 0 and sync.returncode == 0, logs()
    for f in got:
        assert f.image.width == 325 and f.image.encoding == "jpeg"
        assert abs(f.interval_ns) <= 50 * MS
        assert f.interval_ns == f.image.header.stamp_ns - (f.cloud.header.stamp_ns + 50 * MS)
        assert f.header.sync_id == f.image.header.stamp_ns
    assert [f.header.seq for f in got] == sorted(f.header.seq for f in got)
    st = next(iter(status.values()))
    c = st.counters
    assert c["frames"] >= 8 and c["image.decoded"] >= c["frames"] and c["cloud.decoded"] >= c["frames"]
