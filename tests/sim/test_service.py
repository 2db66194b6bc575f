"""The truth publisher as a real process on a real Zenoh session."""

import itertools
import time

import numpy as np
import pytest

from shared import keys
from shared.bus import ZenohBus
from shared.schemas import Odometry, SimTruth
from shared.testing import free_port, peer_env, peer_settings, spawn
from shared.transforms import quat_to_matrix

URL = "sim://field?seed=2&rows=3&length=5&fps=5"


def test_truth_service_publishes_on_the_sim_truth_key_on_the_frame_grid(tmp_path):
    port = free_port()
    env = peer_env(listen_port=port, CABBAGE_SIM_URL=URL, CABBAGE_TRUTH_FPS="5", CABBAGE_ROBOT="r7",
                   CABBAGE_STATUS_PERIOD_S="1")
    proc = spawn(["-m", "services.sim"], env, tmp_path / "sim.log")
    got: list[SimTruth] = []
    odom: list[Odometry] = []
    try:
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus:
            bus.subscribe(keys.sim_truth("r7"), SimTruth, got.append, mode="fifo")
            bus.subscribe(keys.odometry("r7"), Odometry, odom.append, mode="fifo", depth=1024)
            end = time.monotonic() + 40
            def wrapped() -> bool:  # a 5 m field gives the robot 1 m of drive: it starts over every 2 s
                return "starts over" in (tmp_path / "sim.log").read_text()

            while ((len(got) < 4 or len(odom) < 20 or not wrapped()) and time.monotonic() < end
                   and proc.poll() is None):
                time.sleep(0.1)
    finally:
        proc.terminate()
        rc = proc.wait(10)
    log = (tmp_path / "sim.log").read_text()
    assert len(got) >= 3, log
    assert rc == 0, log
    assert "the simulated robot reached the end of its 1.0 m drive and starts over" in log, log
    stamps = np.array([m.header.stamp_ns for m in got])
    assert (stamps % 200_000_000 == 0).all()  # 5 fps grid from start_ns = 0
    assert (np.diff(stamps) > 0).all()
    m = got[-1]
    assert len(m.plants) > 10 and m.info["seed"] == 2
    boxed = [p for p in m.plants if p.box is not None]
    assert boxed and all(0 <= p.occluded <= 1 for p in boxed)
    # Consecutive messages, one robot motion: LiDAR-frame heads move back by speed x dt (0.5 m/s
    # default), except across the field's end, where the robot starts over (seen in robot_xy).
    moved = 0
    for a, b in itertools.pairwise(got):
        dt = (b.header.stamp_ns - a.header.stamp_ns) * 1e-9
        if b.info["robot_xy"][0] - a.info["robot_xy"][0] < 0:
            continue  # wrapped around
        pa, pb = np.array(a.plants[0].head_lidar), np.array(b.plants[0].head_lidar)
        assert np.linalg.norm(pb - pa) == pytest.approx(0.5 * dt, rel=1e-6)
        moved += 1
    assert moved >= 1

    # Odometry at 50 Hz on its own grid: the LiDAR's exact pose, so a head's field position seen
    # through the truth's LiDAR coordinates and the odometry pose of the same instant agree.
    o_stamps = np.array([o.header.stamp_ns for o in odom])
    assert (o_stamps % 20_000_000 == 0).all() and (np.diff(o_stamps) > 0).all()
    by_stamp = {o.header.stamp_ns: o for o in odom}
    common = [t for t in got if t.header.stamp_ns in by_stamp]
    assert common, (stamps, o_stamps[:5])
    for t in common:
        o = by_stamp[t.header.stamp_ns]
        assert o.child_frame_id == "livox_frame" and o.header.frame_id == "odom"
        R = quat_to_matrix(np.array(o.orientation))
        for p in t.plants[:5]:
            field = R @ np.array(p.head_lidar) + np.array(o.position)
            head_field = np.array(p.position_field)
            # the head sits exactly above its base: 1 mm (an 80 ms stale pose is 40 mm off at 0.5 m/s,
            # which the 5 cm this once allowed let through)
            assert np.linalg.norm(field[:2] - head_field[:2]) < 1e-3


def test_no_truth_is_made_while_nobody_subscribes_to_it(tmp_path):
    """The truth serves scoring alone; with no subscriber its id-buffer render is skipped (counted
    as truth.unwatched), and it is published again from the instant one listens."""
    from shared.schemas import Status

    port = free_port()
    env = peer_env(listen_port=port, CABBAGE_SIM_URL=URL, CABBAGE_TRUTH_FPS="5", CABBAGE_ROBOT="r8",
                   CABBAGE_STATUS_PERIOD_S="1")
    proc = spawn(["-m", "services.sim"], env, tmp_path / "sim.log")
    got: list[SimTruth] = []

    def counters(bus) -> dict:
        replies = bus.get(keys.service_status("r8", "sim"), Status, timeout=2.0)
        return replies[0][1].counters if replies else {}

    try:
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus:
            end = time.monotonic() + 30
            while counters(bus).get("truth.unwatched", 0) < 3 and time.monotonic() < end and proc.poll() is None:
                time.sleep(0.2)
            before = counters(bus)
            assert before.get("truth.unwatched", 0) >= 3 and before.get("truth.published", 0) == 0, before
            t0 = time.monotonic()
            bus.subscribe(keys.sim_truth("r8"), SimTruth, got.append, mode="fifo")
            first = None
            while len(got) < 2 and time.monotonic() < t0 + 15:
                if got and first is None:
                    first = time.monotonic() - t0
                time.sleep(0.05)
    finally:
        proc.terminate()
        proc.wait(10)
    log = (tmp_path / "sim.log").read_text()
    assert len(got) >= 2, log
    # the next instants of the 5 fps grid once the subscription is known; a loaded machine's margin
    assert first is not None and first < 5.0, f"the first truth came {first} s after a subscriber listened"
    assert "truth: no subscriber yet: not making it" in log and "truth: a subscriber listens: publishing it" in log, log
