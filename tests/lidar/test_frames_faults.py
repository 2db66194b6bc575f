"""Frame assembly under faults: host clock stepped back, duplicates, reordering, PPS stamps, overflow.

Packets are real Livox datagrams (protocol.py's encoders) decoded and pushed the way the service
does, through :class:`LidarPipeline` (decode -> clock -> frames) or straight into the assembler.
"""

import numpy as np
import pytest

from services.lidar import protocol as p
from services.lidar.frames import FrameAssembler
from services.lidar.pipeline import LidarPipeline

MS = 1_000_000
HOST0 = 1_765_000_000_000_000_000


def datagram(device_ns, seq, timestamp_type=0):
    n = p.POINTS_PER_PACKET[0]
    xyz = np.zeros((n, 3), np.int64)
    xyz[:, 0] = seq  # x (mm) carries the packet number, y the point index
    xyz[:, 1] = np.arange(n)
    xyz[:, 2] = 1
    pts = p.cartesian_points(xyz, np.full(n, 7))
    return p.encode_packet(pts, device_ns, timestamp_type=timestamp_type)


def push_all(asm, order, first_device=5_000_000_000, host_offset_ns=0):
    """Push packets ``order`` (indices on the 1 ms device cadence) with exact host stamps."""
    frames = []
    for i in order:
        d = first_device + i * MS
        frames += asm.push(p.decode_packet(datagram(d, i)), d + host_offset_ns)
    return frames


# ------------------------------------------------------------------ 1. host clock stepped back


def test_host_clock_stepped_back_restarts_the_frame_grid():
    """20 s of packets, then the host clock steps back 60 s: frames keep coming, memory stays flat."""
    pipe = LidarPipeline(period_ns=100_000_000)
    asm = pipe.assembler
    before, after, max_pending = [], [], 0
    n = 20_000
    for i in range(2 * n):
        d = 1_000_000_000 + i * MS
        h = HOST0 + i * MS + 990_000 + 20_000 - (60_000 * MS if i >= n else 0)
        (before if i < n else after).extend(pipe.process(datagram(d, i), h))
        max_pending = max(max_pending, len(asm._pending))
    tail = pipe.flush()
    c = pipe.counters()
    assert c["clock_resets"] == 1  # the estimator saw the step and re-based
    assert asm.stats.restarts == 1
    assert len(before) == 200 and len(after) >= 198  # about one frame per 100 ms on both sides
    # the first is what was pending at the step (the last packet's 2 points past the frame end);
    # then frames on the new grid, 60 s earlier, from the first packet after the step: the 2 that
    # came before the clock confirmed it are held and stamped on the new line, not the old one
    assert after[0].start_ns == HOST0 + 20_000 * MS and len(after[0]) == 2
    assert pipe.restamped == 2
    assert all(HOST0 - 40_000 * MS <= f.start_ns < HOST0 - 20_000 * MS for f in after[1:])
    assert max_pending <= 102  # a frame's packets and a straddler, never the 20,000 that piled up
    # nothing received is lost: every point is in a frame or counted late
    assert sum(len(f) for f in before + after + tail) + c["late_points"] == 2 * n * 100
    assert c["packets_lost"] == 0


def test_an_hour_step_back_is_one_restart_and_bounded():
    asm = FrameAssembler(period_ns=100_000_000)
    frames = push_all(asm, range(500))
    late = []
    for i in range(500, 3_500):
        d = 5_000_000_000 + i * MS
        late += asm.push(p.decode_packet(datagram(d, i)), d - 3_600_000 * MS)
        assert len(asm._pending) <= 101
    assert asm.stats.restarts == 1 and len(frames) == 4 and len(late) == 30
    assert late[0].start_ns == 5_400_000_000 and len(late[0]) == 10_000  # what was pending, flushed
    assert sum(len(f) for f in frames + late + asm.flush()) == 3_500 * 100


@pytest.mark.parametrize("step_ms", [150, 250])
def test_step_back_of_a_few_periods_restarts_after_a_run(step_ms):
    """Under restart_ns, but three packets in a row over a period late: a step, not reordering."""
    pipe = LidarPipeline(period_ns=100_000_000)
    frames, n = [], 3_000
    for i in range(2 * n):
        d = 1_000_000_000 + i * MS
        frames += pipe.process(datagram(d, i), HOST0 + i * MS + 1_010_000 - (step_ms * MS if i >= n else 0))
    frames += pipe.flush()
    c = pipe.counters()
    assert c["clock_resets"] == 1 and pipe.assembler.stats.restarts == 1
    assert c["late_points"] <= 2 * 100  # the run's first two packets, not step_ms of points
    assert sum(len(f) for f in frames) + c["late_points"] == 2 * n * 100


def test_two_very_late_packets_are_reordering_not_a_restart():
    asm = FrameAssembler(period_ns=10_000_000)  # 10 packets a frame
    frames = push_all(asm, [*range(30), *range(32, 60), 30, 31, *range(60, 100)])
    assert asm.stats.restarts == 0 and asm.stats.late_points == 200
    assert asm.stats.reordered == 2 and asm.stats.packets_lost == 0
    assert [len(f) for f in frames] == [1_000] * 3 + [800] + [1_000] * 5


def test_slightly_late_packet_is_not_a_restart():
    """A packet that arrives just after its frame closed loses its early points, nothing else."""
    asm = FrameAssembler(period_ns=100_000_000)
    frames = push_all(asm, [*range(99), 100, 101, 99, *range(102, 300)])
    assert asm.stats.restarts == 0
    assert asm.stats.late_points == 100  # packet 99 belonged to the closed frame 0
    assert [len(f) for f in frames] == [9_900, 10_000]
    # frame 0 did go out without packet 99; in the totals it was late, not lost
    assert [f.packets_lost for f in frames] == [1, 0]
    assert asm.stats.packets_lost == 0 and asm.stats.reordered == 1


def test_pending_is_capped_and_drops_counted():
    """Host stamps that never advance (a stuck clock) cannot grow the pending list without bound."""
    asm = FrameAssembler(period_ns=100_000_000)
    frames = []
    for i in range(5_000):
        d = 5_000_000_000 + i * MS
        frames += asm.push(p.decode_packet(datagram(d, i)), 7_000_000_000)
        assert len(asm._pending) <= asm.max_pending
    tail = asm.flush()
    kept = sum(len(f) for f in frames + tail) // 100
    assert asm.stats.packets_dropped > 0 and kept + asm.stats.packets_dropped == 5_000
    assert asm.max_pending < 1_000


# ------------------------------------------------------------------ 2. duplicates


def test_duplicate_datagrams_are_dropped_and_counted():
    asm = FrameAssembler(period_ns=100_000_000)
    frames = push_all(asm, [i for i in range(300) for _ in (0, 1)])
    assert [(len(f), f.packets) for f in frames] == [(10_000, 100)] * 2
    assert asm.stats.packets_duplicate == 300 and asm.stats.reordered == 0
    assert asm.stats.packets_lost == 0


def test_duplicate_of_an_older_packet_is_dropped():
    asm = FrameAssembler(period_ns=100_000_000)
    frames = push_all(asm, [0, 1, 2, 3, 1, 4, 3, *range(5, 200)])
    assert asm.stats.packets_duplicate == 2 and asm.stats.reordered == 0
    assert len(frames[0]) == 10_000 and frames[0].packets == 100


# ------------------------------------------------------------------ 3. reordering takes a loss back


def test_reordered_packet_takes_its_loss_back():
    asm = FrameAssembler(period_ns=100_000_000)
    frames = push_all(asm, [0, 1, 3, 2, *range(4, 200)])
    assert asm.stats.packets_lost == 0 and asm.stats.reordered == 1
    assert frames[0].packets_lost == 0 and len(frames[0]) == 10_000


def test_reordering_within_a_few_packets_and_true_losses():
    asm = FrameAssembler(period_ns=100_000_000)
    order = [0, 1, 5, 2, 4, 3, 6, 8, 9, *range(10, 50), 55, 51, *range(56, 200)]  # 7, 50, 52-54 lost
    frames = push_all(asm, order)
    assert asm.stats.reordered == 4 and asm.stats.packets_lost == 5
    assert frames[0].packets_lost == 5 and frames[0].packets == 95


# ------------------------------------------------------------------ 4. PPS stamps


def _pps_stream(lost, seconds=5, order=None):
    """A Mid-40 in PPS mode: stamps restart at 0 on each pulse (pulse at device time k s)."""
    pipe = LidarPipeline(period_ns=100_000_000)
    frames = []
    idx = order if order is not None else range(seconds * 1000)
    for i in idx:
        if i in lost:
            continue
        t = 300 * MS + i * MS  # true device time since the first pulse
        frames += pipe.process(
            datagram(t % 1_000_000_000, i, timestamp_type=p.TimestampType.PPS), HOST0 + t + 1_010_000
        )
    return pipe, frames + pipe.flush()


def test_pps_stamps_unwrapped_for_loss_counting():
    rng = np.random.default_rng(4)
    lost = set(rng.choice(np.arange(1, 5_000), 100, replace=False).tolist())
    pipe, frames = _pps_stream(lost)
    c = pipe.counters()
    assert c["packets_lost"] == 100 and c["reordered"] == 0 and c["clock_jumps"] == 0
    assert sum(f.packets_lost for f in frames) == 100
    assert sum(len(f) for f in frames) == 4_900 * 100


def test_pps_reordering_across_a_pulse():
    # packet 699 is the last before the pulse at i = 700 (device time 1 s); it arrives after 700
    order = [*range(699), 700, 699, *range(701, 2_000)]
    pipe, frames = _pps_stream(set(), order=order)
    c = pipe.counters()
    assert c["packets_lost"] == 0 and c["reordered"] == 1 and pipe.assembler.stats.packets_duplicate == 0
    assert c["clock_jumps"] == 0 and sum(len(f) for f in frames) + c["late_points"] == 2_000 * 100


def test_pps_outage_across_a_pulse_is_a_clock_jump_not_a_freeze():
    """700 ms lost across a pulse: stamps are modulo 1 s, so it reads as a 300 ms step back (the
    clock resets on it too). It is re-based after 3 packets, instead of 300 counted reordered."""
    outage = set(range(500, 1_200))  # device time 0.8 s .. 1.5 s, the pulse at 1.0 s
    pipe, frames = _pps_stream(outage | {2_500, 2_501, 2_502})
    c = pipe.counters()
    assert c["reordered"] == 0 and c["clock_jumps"] == 1
    assert c["packets_lost"] == 3  # the later, unambiguous loss; the outage itself reads as a jump
    assert pipe.assembler.stats.packets_duplicate == 0
    # the clock takes a step back for a reboot only at its third packet (a single packet held up
    # on the way is not one): the first two are held until then and stamped on the new line (on
    # the old one they landed before the frame, 200 late points)
    assert sum(len(f) for f in frames) == (5_000 - 703) * 100
    assert pipe.assembler.stats.late_points == 0 and pipe.restamped == 2


# ------------------------------------------------------------------ device clock stepped back


def test_device_clock_stepped_back_is_rebased_not_frozen():
    """A PTP master steps device time back 0.5 s (under the 1 s reboot threshold)."""
    asm = FrameAssembler(period_ns=100_000_000)
    frames = []
    for i in range(2_000):
        if 1_500 <= i < 1_505:
            continue  # truly lost, 0.5 s after the step
        d = 5_000_000_000 + i * MS - (500 * MS if i >= 1_000 else 0)
        frames += asm.push(
            p.decode_packet(datagram(d, i, timestamp_type=p.TimestampType.PTP)), HOST0 + i * MS
        )
    frames += asm.flush()
    s = asm.stats
    assert s.clock_jumps == 1 and s.reordered == 0 and s.packets_duplicate == 0
    assert s.packets_lost == 5
    assert sum(len(f) for f in frames) == 1_995 * 100


def test_a_frame_whose_first_packet_came_second_is_stamped_at_its_earliest_point():
    """Packet 50, the first of the second frame, arrives after 51: the frame's stamp is still its
    earliest point and no offset wraps below it (a wrapped uint32 offset made sync believe the
    frame ran 4.3 s into the future)."""
    asm = FrameAssembler(period_ns=50 * MS)
    base = 10_000_000_000  # on the 50 ms grid
    frames = []
    for i in list(range(50)) + [51, 50] + list(range(52, 160)):
        d = base + i * MS
        frames += asm.push(p.decode_packet(datagram(d, i)), d)
    f = frames[1]
    assert f.stamp_ns == f.start_ns == base + 50 * MS
    assert int(f.t_offset_ns.max()) < 50 * MS and bool(np.all(np.diff(f.t_offset_ns.astype(np.int64)) >= 0))


def test_a_frame_period_whose_offsets_would_wrap_is_refused():
    """Per-point offsets are uint32 ns: a 5 s frame wrapped them silently."""
    from services.lidar.frames import FrameAssembler
    from services.lidar.service import LidarSettings

    with pytest.raises(ValueError, match="under 4 s"):
        FrameAssembler(period_ns=5_000_000_000)
    with pytest.raises(ValueError, match="frame_period_ms"):
        LidarSettings(frame_period_ms=5000)


# ------------------------------------------------------------------ the first packets of a reset


def test_no_frame_is_stamped_in_the_past_after_a_device_reboot():
    """The first packets after a reboot came before the clock confirmed it and were stamped on the
    old line, uptime seconds in the past: the grid restarted for them and a frame went out stamped
    19 s before the previous one."""
    pipe, frames = LidarPipeline(), []
    for i in range(5_000):
        frames += pipe.process(datagram(20_000_000_000 + i * MS, i), HOST0 + i * MS + MS)
    for j in range(3_000):  # rebooted 3 s later: the device clock starts again at 1 s
        frames += pipe.process(datagram(1_000_000_000 + j * MS, j), HOST0 + (8_000 + j) * MS + MS)
    frames += pipe.flush()
    starts = [f.start_ns for f in frames]
    assert starts == sorted(starts) and len(set(starts)) == len(starts)
    assert min(f.stamp_ns for f in frames) >= HOST0
    c = pipe.counters()
    assert (c["clock_resets"], c["restamped"], c["packets_lost"]) == (1, 2, 0)
    assert sum(len(f) for f in frames) + c["late_points"] == 8_000 * 100


def test_a_device_clock_step_forward_does_not_split_a_frame():
    """A PTP step of +3 s: the 2 packets before the clock confirmed it were stamped 3 s ahead, a
    200-point frame went out there, the interval before it was published twice and 3,000 packets
    were counted lost that were not."""
    pipe, frames = LidarPipeline(), []
    for i in range(4_000):
        d = HOST0 + i * MS + (3_000 * MS if i >= 2_050 else 0)
        frames += pipe.process(datagram(d, i, timestamp_type=p.TimestampType.PTP), HOST0 + i * MS + MS)
    frames += pipe.flush()
    starts = [f.start_ns for f in frames]
    assert starts == sorted(starts) and len(set(starts)) == len(starts), "one frame interval published twice"
    c = pipe.counters()
    assert c["packets_lost"] == 0 and c["restamped"] == 2
    assert max(f.end_ns for f in frames) <= HOST0 + 4_001 * MS + 100 * MS  # nothing 3 s ahead


def test_packets_held_over_a_pps_reset_are_restamped_from_their_unwrapped_stamps():
    """An outage across the PPS pulse at 4 s: the packets held while the clock was suspect are
    stamped on the new line from their unwrapped stamps (from the raw ones they landed a few seconds
    back: a frame in the past, an interval published twice)."""
    pipe = LidarPipeline(period_ns=100_000_000)
    frames = []
    for i in range(6000):
        if 3500 <= i < 4200:
            continue
        t = 300 * MS + i * MS
        frames += pipe.process(datagram(t % 1_000_000_000, i, timestamp_type=p.TimestampType.PPS),
                               HOST0 + t + 1_010_000)
    frames += pipe.flush()
    starts = [f.start_ns for f in frames]
    assert starts == sorted(starts) and len(starts) == len(set(starts))
    assert min(f.stamp_ns for f in frames) >= HOST0 + 300 * MS
    assert pipe.counters()["frame_restarts"] == 0


def test_a_duplicate_as_late_as_a_loss_taken_back_is_still_a_duplicate():
    asm = FrameAssembler(period_ns=100_000_000)
    b = 10_000_000_000
    frames = []
    for i in [*range(30), 5, *range(30, 250)]:  # packet 5 again, 25 packets later
        frames += asm.push(p.decode_packet(datagram(b + i * MS, i)), b + i * MS)
    frames += asm.flush()
    assert asm.stats.packets_duplicate == 1 and asm.stats.reordered == 0
    assert sum(len(f) for f in frames) == 250 * 100
