"""Frame assembly on host time: boundaries, point times, loss counting, no-returns."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.lidar import protocol as p
from services.lidar.frames import FrameAssembler
from services.lidar.pipeline import LidarPipeline


def packet(device_ns, seq, data_type=0, no_return_every=0):
    n = p.POINTS_PER_PACKET[data_type]
    xyz = np.zeros((n, 3), np.int64)
    xyz[:, 0] = seq  # x (mm) carries the packet number, y the point index
    xyz[:, 1] = np.arange(n)
    xyz[:, 2] = 1
    if no_return_every:
        xyz[::no_return_every] = 0
    pts = p.cartesian_points(xyz, np.full(n, 7), data_type=0 if data_type == 0 else 2)
    return p.encode_packet(pts, device_ns, data_type=data_type)


def feed(asm, n_packets, host_offset_ns=0, skip=(), first_device=5_000_000_000, **kw):
    frames = []
    for i in range(n_packets):
        if i in skip:
            continue
        d = first_device + i * 1_000_000
        pkt = p.decode_packet(packet(d, i, **kw))
        frames += asm.push(pkt, d + host_offset_ns)
    return frames


def test_frames_of_100_ms_hold_10000_points_in_order():
    asm = FrameAssembler(period_ns=100_000_000)
    frames = feed(asm, 1000)
    assert len(frames) == 9  # the 10th is still open
    for f in frames:
        assert len(f) == 10_000 and f.packets == 100 and f.packets_lost == 0
        assert f.start_ns % 100_000_000 == 0 and f.end_ns - f.start_ns == 100_000_000
        assert f.stamp_ns == f.start_ns  # offset 0: first point exactly on the boundary
        assert np.all(np.diff(f.t_offset_ns.astype(np.int64)) == 10_000)
        assert f.xyz.dtype == np.float32 and f.t_offset_ns.dtype == np.uint32
    tail = asm.flush()
    assert len(tail) == 1 and len(tail[0]) == 10_000


def test_packet_straddling_a_boundary_is_split():
    asm = FrameAssembler(period_ns=100_000_000)
    frames = feed(asm, 400, host_offset_ns=350_000)  # boundary falls at point 65 of a packet
    f = frames[1]
    assert len(f) == 10_000
    assert f.stamp_ns == f.start_ns + 0  # packets start at x.35 ms, so points fall on 10 us grid
    assert (f.stamp_ns - f.start_ns) % 10_000 == 0
    # the first point of the frame is point 65 of a packet that began in the previous frame
    assert f.xyz[0, 1] == pytest.approx(0.065)
    assert f.device_stamp_ns == f.stamp_ns - 350_000
    # every point appears exactly once across frames
    total = sum(len(fr) for fr in frames) + sum(len(fr) for fr in asm.flush())
    assert total == 400 * 100


def test_lost_packets_counted_per_frame():
    asm = FrameAssembler(period_ns=100_000_000)
    frames = feed(asm, 300, skip={10, 11, 12, 150})
    assert [f.packets_lost for f in frames] == [3, 1]
    assert frames[0].packets == 97 and len(frames[0]) == 9_700
    assert asm.stats.packets_lost == 4


def test_no_returns_dropped_and_counted():
    asm = FrameAssembler(period_ns=50_000_000)
    frames = feed(asm, 120, no_return_every=4)
    assert len(frames) == 2
    assert len(frames[0]) == 50 * 75 and frames[0].no_returns == 50 * 25
    keep = FrameAssembler(period_ns=50_000_000, keep_no_returns=True)
    assert len(feed(keep, 120, no_return_every=4)[0]) == 5000


def test_configurable_period_and_extended_type():
    asm = FrameAssembler(period_ns=20_000_000)
    frames = feed(asm, 100, data_type=2)
    assert all(len(f) == 20 * 96 for f in frames)


def test_gap_in_stream_starts_fresh_frame():
    asm = FrameAssembler(period_ns=100_000_000)
    frames = feed(asm, 150)
    more = []
    for i in range(150):
        d = 9_000_000_000 + i * 1_000_000
        more += asm.push(p.decode_packet(packet(d, i)), d)
    assert len(frames) == 1
    assert more[0].start_ns == 5_100_000_000 and len(more[0]) == 5_000  # the half frame before the gap
    assert more[1].start_ns == 9_000_000_000 and len(more[1]) == 10_000
    assert asm.stats.packets_lost == 3_850  # the gap counts as lost packets on the device cadence


def test_device_clock_jump_is_not_loss():
    asm = FrameAssembler(period_ns=100_000_000)
    feed(asm, 50)
    feed(asm, 50, first_device=1_797_000_000_000_000_000)  # e.g. the sensor switched to UTC stamps
    assert asm.stats.packets_lost == 0 and asm.stats.clock_jumps == 1


def test_pipeline_counts_bad_datagrams_and_keeps_good_ones():
    pipe = LidarPipeline(period_ns=100_000_000)
    host0 = 1_765_000_000_000_000_000
    frames = []
    for i in range(250):
        d = 1_000_000_000 + i * 1_000_000
        raw = packet(d, i)
        frames += pipe.process(raw, host0 + i * 1_000_000 + 990_000 + 20_000)
        if i % 10 == 0:
            pipe.process(raw[:100], host0)  # truncated
            pipe.process(b"\x05" + raw[1:9] + b"\x09" + raw[10:], host0)  # unknown data type
            pipe.process(b"\x04" + raw[1:], host0)  # wrong version
    c = pipe.counters()
    assert c["packets"] == 250
    assert c["bad_packet.truncated"] == 25 and c["bad_packet.unknown_data_type"] == 25
    assert c["bad_packet.bad_version"] == 25
    assert sum(len(f) for f in frames) >= 10_000
    # converted stamps are within the 20 us network delay of the true host time
    f = frames[-1]
    true_first = host0 + (f.device_stamp_ns - 1_000_000_000)
    assert abs(f.stamp_ns - true_first) <= 30_000


_STAMPS = st.one_of(st.integers(0, 2**64 - 1), st.integers(0, 10**10))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7]), st.sampled_from([0, 1, 2, 3, 4]), _STAMPS,
                          st.integers(0, 2**63), st.booleans(), st.binary(max_size=40)), max_size=40))
def test_fuzz_pipeline_never_raises(items):
    """Arbitrary mixes of valid-looking and broken packets with wild stamps: counted, never raised."""
    pipe = LidarPipeline(period_ns=10_000_000)
    for data_type, ts_type, stamp, host, truncate, junk in items:
        n = p.PACKET_LEN.get(data_type, 60) - p.PACKET_HEADER_LEN
        head = bytes([5, 0, 1, 0, 0, 0, 0, 0, ts_type, data_type]) + stamp.to_bytes(8, "little")
        raw = head + (junk * (n // max(1, len(junk)) + 1))[:n] if junk else head + bytes(n)
        if truncate:
            raw = raw[: len(raw) // 2]
        for f in pipe.process(raw, host):
            assert f.t_offset_ns.dtype == np.uint32 and len(f.xyz) == len(f.t_offset_ns)
    pipe.flush()
    c = pipe.counters()
    assert c["packets"] + sum(v for k, v in c.items() if k.startswith("bad_packet.")) == len(items)


def test_a_device_stamp_beyond_int64_is_counted_not_raised():
    """Found by the fuzz test: a boot-time stamp of 2**63 ns converts to a small host stamp (the
    clock takes it as its offset) but cannot be held as the frame's int64 device time."""
    pipe = LidarPipeline(period_ns=10_000_000)
    n = p.PACKET_LEN[0] - p.PACKET_HEADER_LEN
    raw = bytes([5, 0, 1, 0, 0, 0, 0, 0, 0, 0]) + (2**63).to_bytes(8, "little") + bytes(n)
    assert pipe.process(raw, 0) == [] and pipe.flush() == []
    assert pipe.counters()["stamps_out_of_range"] == 1
