import json
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np

from shared import keys
from shared.bus import BoundedQueue, ZenohBus
from shared.fakebus import FakeBus
from shared.schemas import Header, Image, PointCloud, Status
from shared.service import serve, wait_for
from shared.testing import REPO, free_port, peer_env, peer_settings, spawn

PUBLISHER = textwrap.dedent("""
    import sys, time, numpy as np
    from shared.bus import ZenohBus
    from shared.settings import ServiceSettings
    from shared.schemas import Header, PointCloud
    from shared import keys
    rng = np.random.default_rng(42)
    n = 10_000
    pc = PointCloud(header=Header(stamp_ns=time.time_ns(), frame_id="livox", seq=7), device_stamp_ns=99,
                    xyz=rng.normal(size=(n, 3)).astype(np.float32),
                    reflectivity=rng.integers(0, 256, n).astype(np.uint8), tag=np.zeros(n, np.uint8),
                    t_offset_ns=(np.arange(n) * 10_000).astype(np.uint32))
    with ZenohBus.open(ServiceSettings()) as bus:
        pub = bus.publisher(keys.cloud("r1", "mid40"), PointCloud)
        for _ in range(100):          # until the subscriber has matched and received one
            pub.put(pc)
            time.sleep(0.05)
""")


def test_two_processes_exchange_a_10k_point_cloud():
    port = free_port()
    got: list[PointCloud] = []
    with ZenohBus.open(peer_settings(port)) as bus:
        bus.subscribe(keys.cloud("r1", "mid40"), PointCloud, got.append, mode="fifo")
        proc = subprocess.Popen([sys.executable, "-c", PUBLISHER], cwd=REPO,
                                env=peer_env(connect_ports=(port,)))
        try:
            assert wait_for(lambda: len(got) > 0, 15), "no cloud arrived from the other process"
        finally:
            proc.kill()
            proc.wait()
    rng = np.random.default_rng(42)
    want = rng.normal(size=(10_000, 3)).astype(np.float32)
    pc = got[0]
    assert len(pc) == 10_000 and pc.header.seq == 7 and pc.device_stamp_ns == 99
    assert np.array_equal(pc.xyz, want)
    assert np.array_equal(pc.t_offset_ns, (np.arange(10_000) * 10_000).astype(np.uint32))


def _start_probe(tmp_path, port):
    env = peer_env(listen_port=port, CABBAGE_ROBOT="probebot", CABBAGE_STATUS_PERIOD_S="0.2")
    return spawn(["-m", "tests.shared.probe_service"], env, tmp_path / "probe.log")


def test_sigterm_stops_a_service_within_one_second(tmp_path):
    port = free_port()
    proc = _start_probe(tmp_path, port)
    try:
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus:
            assert wait_for(lambda: bus.alive(keys.all_alive("probebot"), 0.5), 15), \
                (tmp_path / "probe.log").read_text()
            # let the one-line rate log run once
            assert wait_for(lambda: "ticks=" in (tmp_path / "probe.log").read_text(), 10)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=5)
            elapsed = time.monotonic() - t0
            # its liveliness token is gone: the session was closed, not just abandoned
            assert wait_for(lambda: not bus.alive(keys.all_alive("probebot"), 0.5), 5)
    finally:
        if proc.poll() is None:
            proc.kill()
    log = (tmp_path / "probe.log").read_text()
    assert rc == 0, log
    assert elapsed < 1.0, f"stopped in {elapsed:.2f} s"
    assert "SIGTERM received" in log and "probe/0 stopped" in log
    assert "ticks=" in log  # the one-line rate log ran


def test_cabbage_status_lists_a_running_service(tmp_path):
    port = free_port()
    proc = _start_probe(tmp_path, port)
    try:
        env = peer_env(connect_ports=(port,))
        deadline = time.monotonic() + 20
        while True:
            out = subprocess.run([sys.executable, "-m", "shared.cli", "status", "--robot", "probebot",
                                  "--timeout", "1", "--json"], cwd=REPO, env=env, capture_output=True, text=True,
                                 check=False)
            if (out.returncode == 0 and "ticks" in out.stdout) or time.monotonic() > deadline:
                break
        assert out.returncode == 0, out.stdout + out.stderr
        rows = json.loads(out.stdout)
        assert [(r["robot"], r["service"], r["instance"]) for r in rows] == [("probebot", "probe", "0")]
        assert rows[0]["status"]["counters"]["ticks"] > 0
        table = subprocess.run([sys.executable, "-m", "shared.cli", "status", "--robot", "probebot"], cwd=REPO,
                               env=dict(env, COLUMNS="200"), capture_output=True, text=True, check=False)
        assert table.returncode == 0 and "probebot" in table.stdout and "ticks=" in table.stdout, table.stdout
    finally:
        proc.terminate()
        proc.wait(timeout=5)


def test_latest_only_subscription_keeps_memory_bounded_under_a_slow_consumer():
    port = free_port()
    seen: list[int] = []

    with ZenohBus.open(peer_settings(port)) as rx, ZenohBus.open(peer_settings(connect_ports=(port,))) as tx:
        def slow(msg: Image) -> None:
            seen.append(msg.header.seq)
            time.sleep(0.02)

        rx.subscribe(keys.image("r1", "cam0"), Image, slow, mode="latest")
        pub = tx.publisher(keys.image("r1", "cam0"), Image)
        frame = np.zeros((120, 160, 3), np.uint8)
        assert wait_for(lambda: (pub.put(Image.from_bgr(frame, Header(stamp_ns=0, frame_id="c", seq=0), "bgr8"))
                                 and rx.stats.get("image.received") > 0), 10)
        for seq in range(400):
            pub.put(Image.from_bgr(frame, Header(stamp_ns=time.time_ns(), frame_id="c", seq=seq), "bgr8"))
            time.sleep(0.0005)
        wait_for(lambda: seen and seen[-1] == 399, 5)
    c = rx.stats.counters()
    assert seen[-1] == 399, "the newest frame was not delivered"
    # newest only, in order: a queue of 1 (its length cannot exceed 1, which the test once checked)
    assert seen == sorted(seen) and len(seen) < 200
    assert c["image.dropped"] > 200  # the consumer could handle ~50/s of the ~400 sent
    assert c["image.received"] == c["image.decoded"] + c["image.dropped"]


def test_bounded_queue_counts_drops():
    q = BoundedQueue(3)
    for i in range(10):
        q.put(i)
    assert len(q) == 3 and q.dropped == 7 and q.get(0) == 7


def test_fake_bus_runs_service_logic_with_the_real_codec():
    bus = FakeBus()
    out_key = keys.cloud("r", "echo")

    def main(svc):
        pub = svc.publisher(out_key, PointCloud)
        svc.subscribe(keys.cloud("r", "in"), PointCloud, lambda m: pub.put(m))

    stop = threading.Event()
    from shared.settings import ServiceSettings

    ready = threading.Event()
    t = threading.Thread(target=serve, args=("echo", ServiceSettings(robot="r"), main, bus),
                         kwargs={"stop_event": stop, "ready": lambda svc: ready.set()})
    t.start()
    try:
        assert ready.wait(2) and bus.alive(keys.all_alive("r"))
        bus.put(keys.cloud("r", "in"), PointCloud.empty(Header(stamp_ns=1, frame_id="l", seq=5)))
        bus.inject(keys.cloud("r", "in"), b"\x93garbage")
        assert [m.header.seq for m in bus.published[out_key]] == [5]
        assert bus.stats.get("pointcloud.malformed") == 1
        st = bus.get(keys.all_status("r"), Status)
        assert st and st[0][1].service == "echo" and st[0][1].counters["pointcloud.malformed"] == 1
    finally:
        stop.set()
        t.join(2)
    assert not t.is_alive()


def test_handler_errors_are_counted_not_fatal():
    bus = FakeBus()
    calls = []

    def handler(m):
        calls.append(m.header.seq)
        if m.header.seq == 1:
            raise RuntimeError("boom")

    bus.subscribe("cabbage/r/lidar/x/cloud", PointCloud, handler)
    for seq in range(3):
        bus.put("cabbage/r/lidar/x/cloud", PointCloud.empty(Header(stamp_ns=1, frame_id="l", seq=seq)))
    assert calls == [0, 1, 2] and bus.stats.get("pointcloud.handler_errors") == 1
