"""Livox SDK 1 protocol: golden frames and packets written out byte by byte from the layout."""

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.lidar import protocol as p

HEARTBEAT = bytes.fromhex("AA 01 0F 00 00 00 00 04 D7 00 03 38 BA 8D 0C")


def test_heartbeat_vector_crc16_and_crc32():
    assert p.crc16(HEARTBEAT[:7]) == 0xD704
    assert p.crc32(HEARTBEAT[:11]) == 0x0C8DBA38
    # the header CRC over all 9 header bytes is zero (the SDK's CheckPreamble test)
    assert p.crc16(HEARTBEAT[:9]) == 0


def test_heartbeat_encode_matches_vector():
    assert p.command(0, p.CmdSet.GENERAL, p.GeneralCmd.HEARTBEAT) == HEARTBEAT


def test_heartbeat_parse():
    frame, payload = p.parse(HEARTBEAT)
    assert (frame.cmd_type, frame.seq, frame.cmd_set, frame.cmd_id, frame.data) == (0, 0, 0, 3, b"")
    assert payload == p.Empty()


def _frame_by_hand(cmd_type: int, seq: int, cmd_set: int, cmd_id: int, data: bytes) -> bytes:
    length = 15 + len(data)
    head7 = bytes([0xAA, 0x01, length & 0xFF, length >> 8, cmd_type, seq & 0xFF, seq >> 8])
    # CRC-16/MCRF4XX bit by bit (independent of the table-driven implementation)
    crc = 0x4C49
    for b in head7:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
    body = head7 + bytes([crc & 0xFF, crc >> 8, cmd_set, cmd_id]) + data
    c32 = zlib.crc32(body, 0x564F580A)
    return body + bytes([c32 & 0xFF, (c32 >> 8) & 0xFF, (c32 >> 16) & 0xFF, c32 >> 24])


def test_handshake_golden():
    data = bytes([192, 168, 1, 50]) + bytes([0x9A, 0xC3]) + bytes([0x99, 0xC3])  # 50074 data, 50073 cmd
    raw = _frame_by_hand(0, 0x1234, 0, 1, data)
    assert raw[2:4] == b"\x17\x00" and raw[5:7] == b"\x34\x12"
    enc = p.command(0x1234, p.CmdSet.GENERAL, p.GeneralCmd.HANDSHAKE, p.HandshakeRequest("192.168.1.50", 50074, 50073))
    assert enc == raw
    frame, req = p.parse(raw)
    assert frame.seq == 0x1234
    assert req == p.HandshakeRequest("192.168.1.50", 50074, 50073, None)
    # the Livox SDK types its handshake request as an ack; it still parses as a request
    sdk_style = _frame_by_hand(1, 0x1234, 0, 1, data)
    assert p.command(0x1234, 0, 1, p.HandshakeRequest("192.168.1.50", 50074, 50073), p.CmdType.ACK) == sdk_style
    assert p.parse(sdk_style)[1] == p.HandshakeRequest("192.168.1.50", 50074, 50073, None)
    assert p.parse(_frame_by_hand(1, 0x1234, 0, 1, b"\x00"))[1] == p.ReturnCode(0)  # the device's answer
    # 10-byte firmware form with a sensor port
    req10 = p.parse(_frame_by_hand(0, 1, 0, 1, data + b"\x9b\xc3"))[1]
    assert req10.sensor_port == 50075


def test_broadcast_golden():
    data = b"0TFDFCE00502151" + b"\0" + bytes([1]) + b"\0\0"
    raw = _frame_by_hand(2, 7, 0, 0, data)
    frame, bc = p.parse(raw)
    assert frame.cmd_type == p.CmdType.MSG
    assert bc == p.Broadcast("0TFDFCE00502151", 1, 0)
    assert p.message(7, 0, 0, bc) == raw


def test_heartbeat_ack_golden():
    status = (1 << 0) | (2 << 4) | (1 << 6) | (1 << 13) | (1 << 14) | (1 << 30)
    data = bytes([0, 1, 0]) + struct.pack("<I", status)
    raw = _frame_by_hand(1, 9, 0, 3, data)
    frame, hb = p.parse(raw)
    assert frame.cmd_type == p.CmdType.ACK and frame.seq == 9
    assert (hb.ret_code, hb.state, hb.feature) == (0, 1, 0)
    d = hb.status.as_dict()
    assert d["temp_status"] == 1 and d["volt_status"] == 0 and d["motor_status"] == 2
    assert d["dirty_warn"] == 1 and d["ptp_status"] == 1 and d["time_sync_status"] == 1
    assert d["system_status"] == 1 and d["firmware_err"] == 0
    assert not hb.status.ok
    assert p.StatusCode.build(**d).raw == status
    req = p.CommandFrame(0, 9, 0, 3)
    assert p.ack(req, hb) == raw


@pytest.mark.parametrize(
    ("cmd_set", "cmd_id", "payload", "data"),
    [
        (0, 4, p.SamplingRequest(True), b"\x01"),
        (0, 4, p.SamplingRequest(False), b"\x00"),
        (0, 5, p.CoordinateRequest(True), b"\x01"),
        (0, 6, None, b""),
        (1, 0, p.SetModeRequest(3), b"\x03"),
        (1, 0x0A, p.UtcSyncRequest(26, 12, 12, 8, 123456789), bytes([26, 12, 12, 8]) + struct.pack("<I", 123456789)),
    ],
)
def test_host_commands_golden(cmd_set, cmd_id, payload, data):
    raw = _frame_by_hand(0, 3, cmd_set, cmd_id, data)
    assert p.command(3, cmd_set, cmd_id, payload) == raw
    _, parsed = p.parse(raw)
    assert parsed == (payload if payload is not None else p.Empty())
    # and the device's ack: ret_code 0
    ack = p.ack(p.parse_frame(raw))
    assert ack == _frame_by_hand(1, 3, cmd_set, cmd_id, b"\x00")
    assert p.parse(ack)[1] == p.ReturnCode(0)


def test_abnormal_status_push():
    raw = _frame_by_hand(2, 0, 0, 7, struct.pack("<I", 2 << 2))
    _, msg = p.parse(raw)
    assert msg.status.field("volt_status") == 2


def test_utc_sync_roundtrip_ns():
    req = p.UtcSyncRequest(26, 12, 12, 8, (30 * 60 + 15) * 1_000_000 + 250)
    ns = req.to_ns()
    assert p.UtcSyncRequest.from_ns(ns) == req


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda b: b[:10], "truncated"),
        (lambda b: b"\x55" + b[1:], "bad_sof"),
        (lambda b: b[:7] + bytes([b[7] ^ 1]) + b[8:], "bad_header_crc"),
        (lambda b: b[:-1] + bytes([b[-1] ^ 0x80]), "bad_frame_crc"),
        (lambda b: b[:11] + b"\x00" + b[12:], "bad_frame_crc"),
    ],
)
def test_bad_frames_named(mutate, reason):
    with pytest.raises(p.MalformedFrame) as info:
        p.parse_frame(mutate(HEARTBEAT))
    assert info.value.reason == reason
    assert info.value.raw_len == len(mutate(HEARTBEAT))


def test_unknown_command_and_short_payload():
    with pytest.raises(p.MalformedFrame, match="unknown_command"):
        p.parse(_frame_by_hand(0, 0, 0, 0x42, b""))
    with pytest.raises(p.MalformedFrame, match="short_payload"):
        p.parse(_frame_by_hand(1, 0, 0, 3, b"\x00"))


# --------------------------------------------------------------------------- point packets


def _header(data_type: int, ts_type: int, ts8: bytes, status: int = 0, version: int = 5) -> bytes:
    return bytes([version, 2, 3, 0]) + struct.pack("<I", status) + bytes([ts_type, data_type]) + ts8


def test_packet_type0_golden():
    pts = b"".join(struct.pack("<iiiB", 1000 + i, -2000 - i, 3 * i, i) for i in range(100))
    pts = pts[: 13 * 99] + b"\0" * 13  # the last point is a no-return
    raw = _header(0, 0, struct.pack("<Q", 123_456_789_000), status=1 << 6) + pts
    assert len(raw) == 1318
    pkt = p.decode_packet(raw)
    assert (pkt.version, pkt.slot, pkt.lidar_id, pkt.timestamp_type, pkt.data_type) == (5, 2, 3, 0, 0)
    assert pkt.timestamp_ns == 123_456_789_000
    assert pkt.status.field("dirty_warn") == 1
    c = p.to_cartesian(pkt.points, 0)
    assert c.xyz.dtype == np.float32 and c.xyz.shape == (100, 3)
    np.testing.assert_allclose(c.xyz[5], [1.005, -2.005, 0.015], rtol=1e-6)
    assert c.reflectivity[7] == 7
    assert c.valid[:99].all() and not c.valid[99]
    assert list(c.index[:3]) == [0, 1, 2]


def test_packet_type1_spherical_golden():
    pts = struct.pack("<IHHB", 10_000, 9000, 0, 50) + struct.pack("<IHHB", 2000, 9000, 9000, 5)
    pts += struct.pack("<IHHB", 3000, 0, 0, 1) + b"\0" * 9 * 97
    raw = _header(1, 1, struct.pack("<Q", 1_765_000_000_000_000_000)) + pts
    assert len(raw) == 918
    pkt = p.decode_packet(raw)
    assert pkt.timestamp_type == p.TimestampType.PTP
    c = p.to_cartesian(pkt.points, 1)
    np.testing.assert_allclose(c.xyz[0], [10.0, 0.0, 0.0], atol=1e-5)  # zenith 90 deg, azimuth 0
    np.testing.assert_allclose(c.xyz[1], [0.0, 2.0, 0.0], atol=1e-5)  # azimuth 90 deg
    np.testing.assert_allclose(c.xyz[2], [0.0, 0.0, 3.0], atol=1e-5)  # zenith 0: straight up
    assert c.valid[:3].all() and not c.valid[3:].any()


def test_packet_type2_3_tags():
    pts = struct.pack("<iiiBB", 1, 2, 3, 4, 0b00010100) + b"\x01" * 14 * 95
    pkt = p.decode_packet(_header(2, 0, b"\0" * 8) + pts)
    c = p.to_cartesian(pkt.points, 2)
    assert c.xyz.shape == (96, 3) and c.tag[0] == 0b00010100
    pts3 = struct.pack("<IHHBB", 1500, 9000, 18000, 9, 3) + b"\0" * 10 * 95
    pkt3 = p.decode_packet(_header(3, 0, b"\0" * 8) + pts3)
    c3 = p.to_cartesian(pkt3.points, 3)
    np.testing.assert_allclose(c3.xyz[0], [-1.5, 0, 0], atol=1e-5)
    assert c3.tag[0] == 3 and c3.reflectivity[0] == 9


def test_packet_type4_5_dual_returns():
    rec = struct.pack("<iiiBBiiiBB", 1000, 0, 0, 10, 1, 2000, 0, 0, 20, 2)
    pkt = p.decode_packet(_header(4, 0, b"\0" * 8) + rec * 48)
    assert pkt.n_points == 96
    c = p.to_cartesian(pkt.points, 4)
    assert c.xyz.shape == (96, 3)
    np.testing.assert_allclose(c.xyz[:2, 0], [1.0, 2.0])
    assert list(c.reflectivity[:2]) == [10, 20] and list(c.tag[:2]) == [1, 2]
    assert list(c.index[:4]) == [0, 0, 1, 1]  # both returns of a firing share its time
    rec5 = struct.pack("<HHIBBIBB", 9000, 0, 1000, 1, 0, 0, 0, 0)
    c5 = p.to_cartesian(p.decode_packet(_header(5, 0, b"\0" * 8) + rec5 * 48).points, 5)
    np.testing.assert_allclose(c5.xyz[0], [1, 0, 0], atol=1e-5)
    assert c5.valid[0] and not c5.valid[1]


def test_gps_timestamp():
    us = (12 * 60 + 34) * 1_000_000 + 567_890
    pkt = p.decode_packet(_header(0, 3, bytes([26, 12, 12, 8]) + struct.pack("<I", us)) + b"\0" * 1300)
    # 2026-12-12 08:12:34.567890 UTC
    assert pkt.timestamp_ns == 1_797_033_600 * 1_000_000_000 + 8 * 3600 * 10**9 + us * 1000
    with pytest.raises(p.MalformedPacket, match="bad_timestamp"):
        p.decode_packet(_header(0, 3, bytes([26, 13, 1, 0]) + b"\0" * 4) + b"\0" * 1300)


@pytest.mark.parametrize(
    ("raw", "reason"),
    [
        (b"\x05\x00", "truncated"),
        (_header(0, 0, b"\0" * 8) + b"\0" * 1299, "truncated"),
        (_header(0, 0, b"\0" * 8) + b"\0" * 1301, "oversized"),
        (_header(0, 0, b"\0" * 8, version=4) + b"\0" * 1300, "bad_version"),
        (_header(9, 0, b"\0" * 8) + b"\0" * 1300, "unknown_data_type"),
        (_header(0, 2, b"\0" * 8) + b"\0" * 1300, "unknown_timestamp_type"),
        (_header(6, 0, b"\0" * 8) + b"\0" * 24, "imu_packet"),
    ],
)
def test_bad_packets_named(raw, reason):
    with pytest.raises(p.MalformedPacket) as info:
        p.decode_packet(raw)
    assert info.value.reason == reason and info.value.raw_len == len(raw)


def test_encode_decode_roundtrip():
    rng = np.random.default_rng(1)
    xyz = rng.integers(-50_000, 50_000, (100, 3))
    pts = p.cartesian_points(xyz, rng.integers(0, 255, 100))
    raw = p.encode_packet(pts, 42_000_000, status=5)
    pkt = p.decode_packet(raw)
    assert pkt.timestamp_ns == 42_000_000 and pkt.status.raw == 5
    np.testing.assert_array_equal(pkt.points, pts)


def test_counting_decoder_keeps_good_packets():
    good = p.encode_packet(p.cartesian_points(np.ones((100, 3), int), np.zeros(100, int)), 1000)
    dec = p.CountingDecoder()
    stream = [good, b"junk", good, good[:-3], good[:9] + b"\x07" + good[10:], good]
    out = [dec.decode(b) for b in stream]
    assert [o is not None for o in out] == [True, False, True, False, False, True]
    assert dec.packets == 3
    assert dec.errors == {"truncated": 2, "unknown_data_type": 1}


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=1500))
def test_fuzz_packet_decoder_never_crashes(raw):
    try:
        pkt = p.decode_packet(raw)
    except p.MalformedPacket as exc:
        assert exc.reason
    else:
        p.to_cartesian(pkt.points, pkt.data_type)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64), st.integers(0, 2), st.integers(0, 0xFFFF), st.integers(0, 255), st.integers(0, 255))
def test_fuzz_frames_roundtrip_and_corruption(data, cmd_type, seq, cmd_set, cmd_id):
    raw = p.encode_frame(p.CommandFrame(cmd_type, seq, cmd_set, cmd_id, data))
    assert p.parse_frame(raw) == p.CommandFrame(cmd_type, seq, cmd_set, cmd_id, data)
    # any single flipped bit is caught by one of the two CRCs (or the SOF/length checks)
    for i in range(0, len(raw), max(1, len(raw) // 7)):
        bad = bytearray(raw)
        bad[i] ^= 0x10
        with pytest.raises(p.MalformedFrame):
            p.parse_frame(bytes(bad))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_frame_parser_never_crashes(raw):
    try:
        frame = p.parse_frame(raw)
        p.parse_payload(frame)
    except p.MalformedFrame as exc:
        assert exc.reason
