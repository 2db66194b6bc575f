""".lvx v1 write / read back, header golden bytes, bad files, replay sources."""

import struct
import time

import numpy as np
import pytest

from services.lidar import protocol as p
from services.lidar.lvx import LvxDevice, LvxFormatError, LvxReader, LvxSource, LvxWriter, MemorySource
from services.lidar.pipeline import LidarPipeline


def packets(n, t0=2_000_000_000, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pts = p.cartesian_points(rng.integers(-9000, 9000, (100, 3)), rng.integers(0, 256, 100))
        out.append(p.encode_packet(pts, t0 + i * 1_000_000, status=i % 3))
    return out



def recording(path, n: int):
    """An LVX file of one device holding ``n`` packets of ``packets(n)``; returns (path, packets)."""
    pk = packets(n)
    with LvxWriter(path, [LvxDevice("X")]) as w:
        for raw in pk:
            w.write(raw)
    return path, pk


def test_write_and_read_back(tmp_path):
    path = tmp_path / "a.lvx"
    pk = packets(230)
    dev = LvxDevice("3GGDJ6K00100411", index=0, extrinsic_enable=1, roll=1.5, pitch=-2.0, yaw=90.0, x=0.1, y=-0.2, z=1.2)
    with LvxWriter(path, [dev]) as w:
        for raw in pk:
            w.write(raw)
    assert w.frames == 5  # 50 ms frames of 1 ms packets: 50, 50, 50, 50, 30
    r = LvxReader(path)
    assert r.version == (1, 1, 0, 0) and r.frame_duration_ms == 50
    d = r.devices[0]
    assert d.lidar_code == "3GGDJ6K00100411" and d.extrinsic_enable == 1
    assert d.yaw == pytest.approx(90.0) and d.z == pytest.approx(1.2)
    frames = list(r.frames())
    assert [i for i, _ in frames] == [0, 1, 2, 3, 4]
    assert [len(f) for _, f in frames] == [50, 50, 50, 50, 30]
    back = [raw for _, raw in r.packets()]
    assert back == pk and not r.errors


def test_header_bytes_by_hand(tmp_path):
    path = tmp_path / "h.lvx"
    with LvxWriter(path, [LvxDevice("ABC", index=0)]) as w:
        w.write(packets(1)[0])
    raw = path.read_bytes()
    assert raw[:16] == b"livox_tech" + b"\0" * 6
    assert raw[16:20] == bytes([1, 1, 0, 0])
    assert raw[20:24] == bytes([0x67, 0xA7, 0x0E, 0xAC])
    assert struct.unpack_from("<IB", raw, 24) == (50, 1)
    dev = raw[29:88]
    assert dev[:3] == b"ABC" and dev[32:35] == bytes([0, 1, 0])
    cur, nxt, idx = struct.unpack_from("<QQQ", raw, 88)
    assert (cur, idx) == (88, 0) and nxt == 88 + 24 + 1 + 1318 == len(raw)
    assert raw[112] == 0 and raw[113] == 5  # device index, then the packet's version byte


@pytest.mark.parametrize(
    ("patch", "reason"),
    [
        (lambda b: b"LIVOX_TECH" + b[10:], "signature"),
        (lambda b: b[:20] + b"\0\0\0\0" + b[24:], "magic"),
        (lambda b: b[:17] + b"\x00" + b[18:], "version"),
        (lambda b: b[:40], "truncated device info"),
        (lambda b: b[:88] + struct.pack("<Q", 7) + b[96:], "do not fit"),
        (lambda b: b[:96] + struct.pack("<Q", 100) + b[104:], "do not fit"),
        (lambda b: b[:96] + struct.pack("<Q", 10**9) + b[104:], "file ends at byte 1431 inside frame 0"),
        (lambda b: b + b"\0" * 5, "file ends inside a frame header"),
    ],
)
def test_bad_files_named(tmp_path, patch, reason):
    good = tmp_path / "g.lvx"
    with LvxWriter(good, [LvxDevice("X")]) as w:
        w.write(packets(1)[0])
    bad = tmp_path / "b.lvx"
    bad.write_bytes(patch(good.read_bytes()))
    with pytest.raises(LvxFormatError, match=reason) as info:
        list(LvxReader(bad).packets())
    assert str(bad) in str(info.value)


def test_unknown_data_type_package_is_counted_and_skipped(tmp_path):
    path, _ = recording(tmp_path / "u.lvx", 120)
    data = bytearray(path.read_bytes())
    # corrupt the data type of the 3rd package of the first frame
    first_pkg = 88 + 24
    data[first_pkg + 2 * 1319 + 1 + 9] = 0x33
    path.write_bytes(bytes(data))
    r = LvxReader(path)
    back = list(r.packets())
    assert r.errors["unknown_data_type"] == 1
    assert len(back) == 120 - 48  # the rest of that frame is skipped, later frames survive


def test_a_recording_cut_short_is_replayed_up_to_the_break(tmp_path):
    path, pk = recording(tmp_path / "full.lvx", 230)
    cut = tmp_path / "cut.lvx"
    frame2 = 88 + 2 * (24 + 50 * 1319)
    cut.write_bytes(path.read_bytes()[:frame2 + 24 + 7 * 1319 + 500])  # 7.4 packages into frame 2
    r = LvxReader(cut)
    got = []
    with pytest.raises(LvxFormatError, match=f"file ends at byte {cut.stat().st_size} inside frame 2") as err:
        for _, raw in r.packets():
            got.append(raw)
    assert err.value.offset == frame2 and err.value.path == str(cut)
    assert got == pk[:107] and r.errors["truncated_file"] == 1

    heard = []
    src = LvxSource(cut, realtime=False, on_error=heard.append)
    assert [raw for raw, _ in src.packets()] == pk[:107]  # the replay ends at the break, no exception
    assert heard == [src.error] and src.error.offset == frame2

    looped = LvxSource(cut, realtime=False, loop=True, on_error=heard.append)
    for n, _ in enumerate(looped.packets(), 1):
        if n == 3 * 107:
            looped.stop()
    assert len(heard) == 2  # reported once, though every pass meets the break


def test_fast_replay_feeds_pipeline(tmp_path):
    path, _ = recording(tmp_path / "r.lvx", 500)
    pipe = LidarPipeline()
    frames = []
    for raw, host in LvxSource(path, realtime=False).packets():
        frames += pipe.process(raw, host)
    frames += pipe.flush()
    assert sum(len(f) for f in frames) + pipe.counters()["no_returns"] == 500 * 100
    assert pipe.counters()["packets_lost"] == 0


def test_realtime_replay_is_paced(tmp_path):
    path, _ = recording(tmp_path / "rt.lvx", 200)
    t0 = time.monotonic()
    n = sum(1 for _ in LvxSource(path, realtime=True).packets())
    elapsed = time.monotonic() - t0
    assert n == 200 and 0.18 <= elapsed < 0.6  # 200 packets of 1 ms


def _looped_stamps(path, n: int) -> list[int]:
    """The device stamps of the first ``n`` packets a looping replay of ``path`` sends."""
    src = LvxSource(path, realtime=False, loop=True)
    stamps = []
    for raw, _ in src.packets():
        stamps.append(p.decode_packet(raw).timestamp_ns)
        if len(stamps) == n:
            src.stop()
    return stamps


def test_loop_keeps_device_time_increasing(tmp_path):
    path, _ = recording(tmp_path / "l.lvx", 60)
    assert np.all(np.diff(_looped_stamps(path, 150)) == 1_000_000)


def test_memory_source():
    pk = packets(3)
    assert [h for _, h in MemorySource(pk, host0_ns=10).packets()] == [10, 1_000_010, 2_000_010]
    assert list(MemorySource([(pk[0], 5)]).packets()) == [(pk[0], 5)]


def test_gps_stamped_packets_are_cut_into_frames_of_their_duration(tmp_path):
    """Type 3 stamps are date fields: read as a u64 count, packets 1 ms apart looked ~4e12 ns apart
    and every packet became a frame of its own."""
    from services.lidar import protocol as p
    from services.lidar.lvx import LvxDevice, LvxWriter

    pts = p.cartesian_points(np.ones((100, 3), np.int64), np.full(100, 7))
    t0 = 1_765_000_000_000_000_000
    counts = {}
    for ts_type in (p.TimestampType.NO_SYNC, p.TimestampType.GPS):
        with LvxWriter(tmp_path / f"{int(ts_type)}.lvx", [LvxDevice("0TFDFCE00502151")], frame_duration_ms=50) as w:
            for i in range(1000):  # one second of packets
                w.write(p.encode_packet(pts, t0 + i * 1_000_000, timestamp_type=ts_type))
        counts[int(ts_type)] = w.frames
    assert counts == {0: 20, 3: 20}


def test_a_recording_across_a_sensor_reboot_replays_at_its_pace(tmp_path):
    """Replay paced by device time since the first packet: after a reboot in the recording its
    clock starts over, and everything after it came out at once (fast replay: host stamps 19.5 s
    back)."""
    from services.lidar import protocol as p
    from services.lidar.lvx import LvxDevice, LvxSource, LvxWriter

    pts = p.cartesian_points(np.ones((100, 3), np.int64), np.full(100, 7))
    with LvxWriter(tmp_path / "reboot.lvx", [LvxDevice("0TFDFCE00502151")]) as w:
        for i in range(500):
            w.write(p.encode_packet(pts, 20_000_000_000 + i * 1_000_000))
        for i in range(500):  # rebooted: its clock starts again at 1 s
            w.write(p.encode_packet(pts, 1_000_000_000 + i * 1_000_000))
    fast = np.array([h for _, h in LvxSource(tmp_path / "reboot.lvx", realtime=False).packets()])
    assert np.all(np.diff(fast) == 1_000_000)


MS = 1_000_000


def _packet(device_ns: int, seq: int, timestamp_type: int = 0) -> bytes:
    pts = p.cartesian_points(np.full((100, 3), seq % 9000), np.full(100, 7))
    return p.encode_packet(pts, device_ns, timestamp_type=timestamp_type)


@pytest.mark.parametrize("kind", ["pps", "reboot"])
def test_looping_a_pps_or_rebooting_recording_goes_on(tmp_path, kind):
    """The next pass's shift grows by the pass's replay time: a PPS recording (stamps modulo 1 s)
    or one across a reboot (stamps start over) made it negative, and struct.pack ended the service."""
    path = tmp_path / f"{kind}.lvx"
    with LvxWriter(path, [LvxDevice("0TFDFCE00502151")]) as w:
        if kind == "pps":
            for i in range(1500):  # 0.6 s .. 2.1 s of device time
                w.write(_packet((600 * MS + i * MS) % 1_000_000_000, i, p.TimestampType.PPS))
        else:
            for i in range(500):
                w.write(_packet(20_000_000_000 + i * MS, i))
            for i in range(500):
                w.write(_packet(1_000_000_000 + i * MS, i))
    stamps = _looped_stamps(path, 4000)
    assert len(stamps) == 4000
    if kind == "pps":  # passed through as recorded: each pass the same sawtooth
        assert stamps[1500:3000] == stamps[:1500]
