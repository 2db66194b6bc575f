"""The real chain: virtual Mid-40 over UDP -> lidar service -> sync <- camera (simulator), over Zenoh.

Four parties, three of them processes: this test hosts the virtual sensor and subscribes to the
synced frames. The clouds' host stamps come from the lidar service's clock conversion, the images'
from the camera's host clock: the pairs must be within the 50 ms max interval of each other.
"""

import socket

import numpy as np
import pytest
import yaml

from services.lidar.virtual import VirtualConfig, VirtualMid40
from shared import keys
from shared.bus import ZenohBus
from shared.schemas import SyncedFrame
from shared.service import wait_for
from shared.testing import free_port, peer_env, peer_settings, spawn

MS = 1_000_000


@pytest.mark.parametrize("mode", ["nearest", "window"])
def test_sync_pairs_simulated_camera_with_lidar_service_clouds(tmp_path, mode):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump({"field": {"rows": 1, "length_m": 4.0, "weeds_per_m2": 1.0, "clods_per_m2": 2.0}}))
    disc = free_port(socket.SOCK_DGRAM)
    lidar_port, cam_port, sync_port = free_port(), free_port(), free_port()
    common = {"CABBAGE_ROBOT": "chain", "CABBAGE_CAM": "c0", "CABBAGE_LIDAR": "mid40", "CABBAGE_STATUS_PERIOD_S": "1",
              "CABBAGE_MODE": mode, "CABBAGE_WINDOW_MS": "15"}
    logs = {name: tmp_path / f"{name}.log" for name in ("lidar", "camera", "sync")}
    procs = [
        spawn(["-m", "services.lidar"], peer_env(lidar_port, CABBAGE_DISCOVERY_PORT=str(disc),
                                                 CABBAGE_BIND_IP="127.0.0.1", **common), logs["lidar"]),
        spawn(["-m", "services.camera"], peer_env(
            cam_port, CABBAGE_SOURCE=f"sim://field?fps=10&scale=0.2&config={cfg}", **common), logs["camera"]),
        spawn(["-m", "services.sync"], peer_env(sync_port, connect_ports=(lidar_port, cam_port), **common),
              logs["sync"]),
    ]

    def out():
        return "\n".join(f"--- {k}\n{v.read_text()}" for k, v in logs.items())

    got: list[SyncedFrame] = []
    vcfg = VirtualConfig(discovery_addr=("127.0.0.1", disc), broadcast_interval_s=0.2, clock_offset_ns=42_000_000_000)
    try:
        with VirtualMid40(vcfg), ZenohBus.open(peer_settings(connect_ports=(sync_port,))) as bus:
            bus.subscribe(keys.frame("chain", "c0"), SyncedFrame, got.append, mode="fifo", depth=64)
            assert wait_for(lambda: len(got) >= 10, 40), out()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=10)
    assert all(p.returncode == 0 for p in procs), out()
    late = got[3:]  # the first clouds come while the clock estimate is still settling
    for f in late:
        assert f.mode == mode and f.cloud.time_mode == "boot"
        assert f.header.sync_id == f.image.header.stamp_ns and f.image.width == 325
        # the device clock started at 42 s; the cloud carries both clocks, the host one near the image
        assert f.cloud.device_stamp_ns < 100 * 1_000_000_000 < f.cloud.header.stamp_ns
    assert len({f.header.sync_id for f in got}) == len(got)
    if mode == "nearest":
        for f in late:
            assert len(f.cloud) > 5000 and abs(f.interval_ns) <= 50 * MS
            # the frame's centre on the lidar's host-time grid, not first kept point + period/2
            s, p = f.cloud.header.stamp_ns, f.cloud.period_ns
            assert f.interval_ns == f.image.header.stamp_ns - (s - s % p + p // 2)
        # Both run at 10 Hz with an arbitrary phase between them: the pairing is stable, so the
        # interval stays at that phase give or take stamp jitter (a camera slot missed under load
        # restarts its schedule and may move the phase once: hence "most", not "all").
        intervals = np.array([f.interval_ns for f in late])
        assert np.mean(np.abs(intervals - np.median(intervals)) < 5 * MS) >= 0.7, intervals
    else:
        for f in late:
            t = f.cloud.point_times_ns()
            stamp = f.image.header.stamp_ns
            # 30 ms of a 100,000 points/s sensor (minus no-returns)
            assert len(t) > 1000 and t.min() >= stamp - 15 * MS and t.max() <= stamp + 15 * MS
            assert f.interval_ns == 0
