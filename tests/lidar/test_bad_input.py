"""Bad Livox datagrams on every UDP port of the lidar service, with a virtual Mid-40 streaming over
real UDP and the status read over real Zenoh: each is counted by reason with the port it came in on,
the connection, the clock estimate and the stream of good packets around them are untouched."""

import socket
import struct
import time

import numpy as np

from services.lidar import protocol as p
from services.lidar.service import LidarSettings, main
from services.lidar.virtual import VirtualConfig, VirtualMid40
from shared import keys
from shared.schemas import PointCloud
from shared.service import wait_for
from shared.testing import free_port
from tests.lidar.test_service import write_lvx
from tests.shared.badinput import running


def _reheader(frame: bytes, **fields) -> bytes:
    """A command frame with header fields changed and its header CRC made right again, so the
    defect looked at is the field itself (``version``: byte 1; ``length``: bytes 2-3)."""
    b = bytearray(frame)
    if "version" in fields:
        b[1] = fields["version"]
    if "length" in fields:
        struct.pack_into("<H", b, 2, fields["length"])
    struct.pack_into("<H", b, 7, p.crc16(bytes(b[:7])))
    return bytes(b)


def bad_frames() -> dict[str, bytes]:
    """Control frames (command or discovery port) with each defect, keyed by the reason expected."""
    good = p.command(77, p.CmdSet.GENERAL, p.GeneralCmd.HEARTBEAT)
    crc = bytearray(good)
    crc[-1] ^= 0xFF
    hcrc = bytearray(good)
    hcrc[7] ^= 0xFF
    return {"truncated": good[:6], "bad_sof": b"\x55" + good[1:], "bad_header_crc": bytes(hcrc),
            "bad_frame_crc": bytes(crc), "bad_version": _reheader(good, version=9),
            "bad_length": _reheader(good, length=len(good) + 40)}


def bad_packets() -> dict[str, bytes]:
    """Point-data datagrams with each defect, keyed by the reason expected."""
    good = p.encode_packet(p.cartesian_points(np.full((100, 3), 1000), np.ones(100, int)), 10**9)
    unknown, imu = bytearray(good), bytearray(good)
    unknown[9], imu[9] = 9, 6
    return {"truncated": good[:-7], "oversized": good + b"\0" * 13, "bad_version": b"\x04" + good[1:],
            "unknown_data_type": bytes(unknown), "imu_packet": bytes(imu)}


def test_bad_datagrams_on_every_port_are_counted_by_reason_and_port_and_the_stream_goes_on():
    disc = free_port(socket.SOCK_DGRAM)
    st = LidarSettings(robot="rl", lidar="mid40", discovery_port=disc, bind_ip="127.0.0.1", clock_publish_s=0.1)
    vcfg = VirtualConfig(discovery_addr=("127.0.0.1", disc), broadcast_interval_s=0.1)
    with VirtualMid40(vcfg), running("lidar", st, main) as h, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
        clouds: list[PointCloud] = []
        h.sender.subscribe(keys.cloud("rl", "mid40"), PointCloud, clouds.append, mode="fifo", depth=256)
        assert wait_for(lambda: len(clouds) >= 3, 10.0)
        before = h.status()
        ports = before.info["driver"]["host_ports"]
        clock0 = before.info["clock"]
        for reason, raw in bad_packets().items():
            junk.sendto(raw, ("127.0.0.1", ports["data"]))
        for reason, raw in bad_frames().items():
            junk.sendto(raw, ("127.0.0.1", ports["cmd"]))
            junk.sendto(raw, ("127.0.0.1", disc))
        n = len(clouds)

        def all_counted() -> bool:
            c = h.status().counters
            return (all(c.get(f"pipeline.bad_packet.{r}") == 1 for r in bad_packets())
                    and all(c.get(f"driver.bad_command.{r}") == 1 and c.get(f"driver.bad_discovery.{r}") == 1
                            for r in bad_frames()))

        assert wait_for(all_counted, 5.0), h.status().counters
        status = h.status()
        last = status.info["last_errors"]
        for reason in bad_packets():
            text = last[f"pipeline.bad_packet.{reason}"]
            assert text.startswith(f"data port {ports['data']}: point packet: {reason} at byte"), text
        for reason in bad_frames():
            assert last[f"driver.bad_command.{reason}"].startswith(
                f"command port {ports['cmd']}, from 127.0.0.1:{junk.getsockname()[1]}: command frame: {reason}")
            assert last[f"driver.bad_discovery.{reason}"].startswith(f"discovery port {disc}, from 127.0.0.1:")
        # the connection, the clock estimate and the good stream around the junk are untouched
        assert wait_for(lambda: len(clouds) >= n + 3, 5.0)
        time.sleep(0.3)  # a mirror period: what the counters say now includes the newest clouds
        after = h.status()
        assert after.info["driver"]["state"] == "connected" and after.counters["driver.connects"] == 1
        assert after.info["clock"]["resets"] == clock0["resets"] == 0
        assert after.counters.get("packets_lost", 0) == 0 and after.counters.get("pipeline.packets_lost", 0) == 0
        seqs = [c.header.seq for c in clouds]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # not one frame skipped


def test_an_lvx_file_cut_short_is_named_in_the_status_and_what_was_read_is_replayed(tmp_path):
    full, cut = tmp_path / "full.lvx", tmp_path / "cut.lvx"
    write_lvx(full, n=500)
    cut.write_bytes(full.read_bytes()[:-5000])  # the recorder killed mid-write
    st = LidarSettings(robot="rl", lidar="mid40", source="lvx", lvx_path=str(cut), lvx_realtime=False,
                       clock_publish_s=0.1)
    with running("lidar", st, main) as h:
        h.wait_counter("frames", 5, timeout=10)
        last = h.wait_counter("lvx_format_errors", 1).info["last_errors"]["lvx_format_errors"]
        assert last.startswith(f".lvx file {cut}: stops at byte ") and "file ends at byte" in last, last
        status = h.status()
        assert status.info["pipeline"]["packets"] > 450 and not status.info["pipeline"].get("bad_packet.truncated")
