"""The LiDAR service: .lvx replay on the fake bus, and the real process over Zenoh + UDP."""

import socket
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from services.lidar import protocol as p
from services.lidar.lvx import LvxDevice, LvxWriter
from services.lidar.service import LidarSettings, main
from services.lidar.virtual import VirtualConfig, VirtualMid40
from shared import keys
from shared.codec import decode
from shared.fakebus import FakeBus
from shared.schemas import ClockState, PointCloud, Status
from shared.service import serve, wait_for
from shared.testing import REPO, free_port, peer_env, terminate


def write_lvx(path, n=1500):
    rng = np.random.default_rng(0)
    with LvxWriter(path, [LvxDevice("0TFDFCE00502151")]) as w:
        for i in range(n):
            xyz = rng.integers(500, 5000, (100, 3))
            xyz[::10] = 0  # some no-returns
            w.write(p.encode_packet(p.cartesian_points(xyz, rng.integers(0, 255, 100)), 3_000_000_000 + i * 1_000_000))


def test_lvx_replay_on_fake_bus(tmp_path):
    path = tmp_path / "run.lvx"
    write_lvx(path)
    settings = LidarSettings(source="lvx", lvx_path=str(path), lvx_realtime=False, exit_at_end=True,
                             robot="r1", lidar="front", clock_publish_s=0.05)
    bus = FakeBus()
    done = threading.Event()
    t = threading.Thread(target=lambda: (serve("lidar", settings, main, bus=bus), done.set()), daemon=True)
    t.start()
    assert done.wait(10.0)
    clouds = bus.published[keys.cloud("r1", "front")]
    assert len(clouds) == 16  # 1.5 s of packets; replay starts at an arbitrary host time, off the 100 ms grid
    assert all(isinstance(c, PointCloud) for c in clouds)
    assert [c.header.seq for c in clouds] == list(range(16))
    assert sum(len(c) for c in clouds) == 1500 * 90
    c = clouds[3]
    assert c.header.frame_id == "livox_frame" and c.time_mode == "boot" and c.packets == 100
    assert c.xyz.dtype == np.float32 and c.t_offset_ns.dtype == np.uint32
    # both clocks kept: host stamps advance with device stamps
    d = np.diff([x.header.stamp_ns for x in clouds[1:]]), np.diff([x.device_stamp_ns for x in clouds[1:]])
    np.testing.assert_allclose(d[0], d[1], atol=20_000)
    ((_, st),) = bus.get(keys.status("r1", "lidar", "0"), Status)
    assert st.info["pipeline"]["packets"] == 1500 and st.info["pipeline"]["no_returns"] == 15_000
    assert bus.published[keys.clock("r1", "front")], "no ClockState published"


def test_service_process_streams_virtual_mid40_over_zenoh(tmp_path):
    disc = free_port(socket.SOCK_DGRAM)
    zport = free_port()
    env = peer_env(None, (zport,), CABBAGE_ROBOT="r9", CABBAGE_LIDAR="mid40", CABBAGE_DISCOVERY_PORT=str(disc),
                   CABBAGE_BIND_IP="127.0.0.1", CABBAGE_STATUS_PERIOD_S="1", CABBAGE_CLOCK_PUBLISH_S="0.3")
    vcfg = VirtualConfig(discovery_addr=("127.0.0.1", disc), broadcast_interval_s=0.2, clock_skew_ppm=-60.0)
    got: list[PointCloud] = []
    clocks: list[ClockState] = []
    proc = subprocess.Popen([sys.executable, "-m", "services.lidar"], env=env, cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    try:
        with VirtualMid40(vcfg) as dev, zenoh.open(_listen_conf(zport)) as session:
            def on_cloud(sample):
                got.append(decode(sample.payload.to_bytes(), str(sample.key_expr), str(sample.encoding), PointCloud))

            def on_clock(sample):
                clocks.append(decode(sample.payload.to_bytes(), str(sample.key_expr), str(sample.encoding), ClockState))

            s1 = session.declare_subscriber(keys.cloud("r9", "mid40"), on_cloud)
            s2 = session.declare_subscriber(keys.clock("r9", "mid40"), on_clock)
            assert wait_for(lambda: len(got) >= 12, 20.0), _out(proc)
            replies = list(session.get(keys.status("r9", "lidar", "0"), timeout=2.0))
            s1.undeclare()
            s2.undeclare()
            truth = [abs(c.header.stamp_ns - dev.true_host_ns(c.device_stamp_ns)) for c in got[-5:]]
        # A frame's stamp is its first point's host instant: the clock model takes each packet's
        # 1 ms of measuring off its arrival; without that the stamps would run ~0.9 ms late.
        assert max(truth) < 3_000_000 and np.median(truth) < 600_000, truth
        assert all(c.packets_lost == 0 for c in got[2:])
        # each cloud says the interval it collected for (sync's window coverage reads it)
        assert all(c.frame_start_ns <= c.header.stamp_ns < c.frame_end_ns for c in got)
        assert all(c.frame_end_ns - c.frame_start_ns == c.period_ns for c in got[1:-1])
        assert len(got[-1]) > 5000
        assert clocks and clocks[-1].mode == "boot" and clocks[-1].samples > 300
        # skew accuracy needs more than the ~1.5 s this test runs (see test_clock and `cabbage bench lidar`)
        assert clocks[-1].offset_ns != 0 and clocks[-1].ref_device_ns > 0
        ok = [r.ok for r in replies if r.ok is not None]
        assert ok, "status queryable did not answer"
        st = decode(ok[0].payload.to_bytes(), str(ok[0].key_expr), str(ok[0].encoding), Status)
        assert st.info["driver"]["state"] == "connected" and st.counters["datagrams"] > 1000
        rc, took = terminate(proc)
        assert rc == 0 and took < 2.5
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _listen_conf(port):
    # the test listens and the service connects: the link is up as soon as the service's session opens
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def _out(proc):
    if proc.poll() is None:
        return "process still running"
    return proc.stdout.read().decode(errors="replace")[-3000:]


def test_service_process_replays_lvx_over_zenoh(tmp_path):
    path = tmp_path / "field.lvx"
    write_lvx(path, n=1200)
    zport = free_port()
    env = peer_env(None, (zport,), CABBAGE_ROBOT="r8", CABBAGE_LIDAR="rec", CABBAGE_SOURCE="lvx",
                   CABBAGE_LVX_PATH=str(path), CABBAGE_LVX_REALTIME="true", CABBAGE_EXIT_AT_END="true")
    got: list[PointCloud] = []
    with zenoh.open(_listen_conf(zport)) as session:
        sub = session.declare_subscriber(
            keys.cloud("r8", "rec"),
            lambda s: got.append(decode(s.payload.to_bytes(), str(s.key_expr), str(s.encoding), PointCloud)))
        # the subscriber is declared before the process starts, so the first frame is not missed
        proc = subprocess.Popen([sys.executable, "-m", "services.lidar"], env=env, cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            rc = proc.wait(20.0)
        finally:
            if proc.poll() is None:
                proc.kill()
        time.sleep(0.2)
        sub.undeclare()
    assert rc == 0, proc.stdout.read().decode(errors="replace")[-2000:]
    # 1.2 s replayed in real time: 12 or 13 frames (the replay starts off the 100 ms grid)
    assert sum(c.packets for c in got) >= 1100, len(got)
    assert all(c.packets_lost == 0 for c in got)
    gaps = np.diff([c.header.stamp_ns for c in got[1:-1]])
    np.testing.assert_allclose(gaps, 100_000_000, atol=2_000_000)


def test_cli_virtual_broadcasts_over_udp():
    port = free_port(socket.SOCK_DGRAM)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(8.0)
        proc = subprocess.Popen([sys.executable, "-m", "shared.cli", "lidar", "virtual", "--cmd-port", "0", "--duration", "3",
                                 "--discovery", f"127.0.0.1:{port}", "--code", "CLI000000000001"],
                                cwd=REPO, env=peer_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            raw, _ = s.recvfrom(2048)
        finally:
            proc.terminate()
            proc.wait(5)
    assert p.parse(raw)[1] == p.Broadcast("CLI000000000001", p.DeviceType.MID40)


def test_unopenable_source_is_a_clear_error(tmp_path):
    env = peer_env(None, (), CABBAGE_SOURCE="lvx", CABBAGE_LVX_PATH=str(tmp_path / "missing.lvx"))
    out = subprocess.run([sys.executable, "-m", "services.lidar"], env=env, cwd=REPO, capture_output=True, timeout=30,
                         check=False)
    assert out.returncode == 2
    assert b"cannot open .lvx file" in out.stderr and b"missing.lvx" in out.stderr


def test_truncated_lvx_is_replayed_up_to_the_break_and_exit_at_end_is_honoured(tmp_path):
    """A recording cut short (the recorder killed mid-write) is bad input, not a dead worker."""
    full = tmp_path / "full.lvx"
    write_lvx(full)
    cut = tmp_path / "trunc.lvx"
    cut.write_bytes(full.read_bytes()[:700_000])
    env = peer_env(None, (), CABBAGE_SOURCE="lvx", CABBAGE_LVX_PATH=str(cut), CABBAGE_LVX_REALTIME="false",
                   CABBAGE_EXIT_AT_END="true")
    out = subprocess.run([sys.executable, "-m", "services.lidar"], env=env, cwd=REPO, capture_output=True, text=True,
                         timeout=30, check=False)
    assert out.returncode == 0, out.stderr
    assert f"replay of {cut} stops at byte 659828: file ends at byte 700000 inside frame 10" in out.stderr
    assert "Traceback" not in out.stderr and "source ended" in out.stderr


def test_bad_datagrams_show_in_service_counters():
    disc = free_port(socket.SOCK_DGRAM)
    settings = LidarSettings(robot="r7", discovery_port=disc, bind_ip="127.0.0.1", clock_publish_s=0.1,
                             loss_timeout_s=1.0)
    bus = FakeBus()
    stop = threading.Event()
    vcfg = VirtualConfig(discovery_addr=("127.0.0.1", disc), broadcast_interval_s=0.1)
    with VirtualMid40(vcfg):
        t = threading.Thread(target=serve, args=("lidar", settings, main), kwargs={"bus": bus, "stop_event": stop},
                             daemon=True)
        t.start()
        try:
            assert wait_for(lambda: bus.published.get(keys.cloud("r7", "lidar0")), 5.0)
            ((_, st),) = bus.get(keys.status("r7", "lidar", "0"), Status)
            port = st.info["driver"]["host_ports"]["data"]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
                for _ in range(20):
                    junk.sendto(b"\x05" * 40, ("127.0.0.1", port))
            assert wait_for(lambda: bus.stats.get("pipeline.bad_packet.truncated") == 20, 3.0), bus.stats.counters()
            assert bus.stats.get("driver.connects") >= 1
        finally:
            stop.set()
            t.join(3.0)
    assert not t.is_alive()
