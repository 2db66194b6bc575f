""".lvx (Livox Viewer format v1) reader and writer, and the packet sources behind one interface.

Layout (little-endian, packed; Livox "LVX Specifications" v1.1 and livox_ros_driver
``lvx_file.h``)::

    public header   24  char[16] "livox_tech" + NULs, u8[4] version {1,1,0,0}, u32 magic 0xAC0EA767
    private header   5  u32 frame duration (ms, 50), u8 device count
    device info     59  char[16] lidar broadcast code, char[16] hub code, u8 index, u8 type,
                        u8 extrinsic enable, f32 roll, pitch, yaw (deg), f32 x, y, z (m)
    frame header    24  u64 current offset, u64 next offset, u64 frame index
    package         1 + datagram: u8 device index, then the UDP point packet as received
                    (version, slot, id, reserved, status, timestamp type, data type, stamp, points)

A source yields ``(datagram, host_receive_ns)`` pairs: :class:`MemorySource` (tests),
:class:`LvxSource` (replay in real time or as fast as possible) and the live UDP source in
:mod:`.driver` all feed the same :class:`~services.lidar.pipeline.LidarPipeline`.
"""

from __future__ import annotations

import mmap
import os
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Protocol, Self

from .protocol import (
    MID40_POINT_INTERVAL_NS,
    PACKET_HEADER_LEN,
    PACKET_LEN,
    PACKET_LEN_IMU,
    POINTS_PER_PACKET,
    TimestampType,
    decode_timestamp,
)

# steps between consecutive packets of a recording that replay takes as the device clock's reset
_REPLAY_BACK_NS, _REPLAY_JUMP_NS = 100_000_000, 1_000_000_000

SIGNATURE = b"livox_tech"
MAGIC = 0xAC0EA767
VERSION = (1, 1, 0, 0)
PUBLIC_HEADER = struct.Struct("<16s4BI")
PRIVATE_HEADER = struct.Struct("<IB")
DEVICE_INFO = struct.Struct("<16s16sBBB6f")
FRAME_HEADER = struct.Struct("<QQQ")
assert (PUBLIC_HEADER.size, PRIVATE_HEADER.size, DEVICE_INFO.size, FRAME_HEADER.size) == (24, 5, 59, 24)


class LvxFormatError(Exception):
    """A .lvx file that does not follow the format; names the file, the offset and the reason."""

    def __init__(self, path: str, offset: int, reason: str):
        self.path, self.offset, self.reason = path, offset, reason
        super().__init__(f"{path}: {reason} at byte {offset}")


@dataclass(frozen=True, slots=True)
class LvxDevice:
    """One device info block (extrinsics in degrees and metres)."""

    lidar_code: str
    hub_code: str = ""
    index: int = 0
    device_type: int = 1  # Mid-40
    extrinsic_enable: int = 0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0

    def pack(self) -> bytes:
        return DEVICE_INFO.pack(
            self.lidar_code.encode("ascii"), self.hub_code.encode("ascii"), self.index, self.device_type,
            self.extrinsic_enable, self.roll, self.pitch, self.yaw, self.x, self.y, self.z,
        )

    @classmethod
    def unpack(cls, raw: bytes) -> LvxDevice:
        code, hub, idx, dtype, ext, *f = DEVICE_INFO.unpack(raw)
        return cls(code.split(b"\0", 1)[0].decode("ascii", "replace"), hub.split(b"\0", 1)[0].decode("ascii", "replace"),
                   idx, dtype, ext, *f)


def _datagram_len(data_type: int) -> int | None:
    if data_type == 6:
        return PACKET_LEN_IMU
    return PACKET_LEN.get(data_type)


class LvxWriter:
    """Write point packets into a .lvx v1 file; frames are cut every ``frame_duration_ms`` of
    device time. Use as a context manager (or call :meth:`close`)."""

    def __init__(self, path: str | Path, devices: Iterable[LvxDevice], frame_duration_ms: int = 50):
        self.path = str(path)
        self.devices = list(devices)
        if not 1 <= len(self.devices) <= 255:
            raise ValueError("an .lvx file holds 1 to 255 devices")
        self.frame_ns = int(frame_duration_ms) * 1_000_000
        self._f: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - held open across write() calls, closed by close()
        self._f.write(PUBLIC_HEADER.pack(SIGNATURE, *VERSION, MAGIC))
        self._f.write(PRIVATE_HEADER.pack(int(frame_duration_ms), len(self.devices)))
        for d in self.devices:
            self._f.write(d.pack())
        self._buf: list[bytes] = []
        self._frame_start: int | None = None
        self.frames = 0
        self.packets = 0

    def write(self, datagram: bytes, device_index: int = 0) -> None:
        """Append one UDP point packet as received from the device."""
        if len(datagram) < PACKET_HEADER_LEN or _datagram_len(datagram[9]) != len(datagram):
            raise ValueError(f"not a point packet: {len(datagram)} bytes, data type {datagram[9] if len(datagram) > 9 else '?'}")
        try:  # GPS-type stamps are date fields, not a count: frames are cut on decoded time
            stamp = decode_timestamp(datagram[8], datagram[10:18])
        except ValueError:
            (stamp,) = struct.unpack_from("<Q", datagram, 10)
        if self._frame_start is None:
            self._frame_start = stamp
        elif stamp >= self._frame_start + self.frame_ns or stamp < self._frame_start:
            self._write_frame()
            self._frame_start = stamp
        self._buf.append(bytes((device_index,)) + bytes(datagram))
        self.packets += 1

    def _write_frame(self) -> None:
        if not self._buf:
            return
        data = b"".join(self._buf)
        cur = self._f.tell()
        self._f.write(FRAME_HEADER.pack(cur, cur + FRAME_HEADER.size + len(data), self.frames))
        self._f.write(data)
        self._buf.clear()
        self.frames += 1

    def close(self) -> None:
        if not self._f.closed:
            self._write_frame()
            self._f.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LvxReader:
    """Read a .lvx v1 file. Headers are checked on open (:class:`LvxFormatError`); packages with
    an unknown data type are counted in ``errors`` and the rest of their frame is skipped."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        # mapped, not read: an hour of Mid-40 data is about 4.7 GB (the pages are read as replayed)
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            self._data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        d = self._data
        if len(d) < PUBLIC_HEADER.size + PRIVATE_HEADER.size:
            raise LvxFormatError(self.path, len(d), "file shorter than its headers")
        sig, *ver, magic = PUBLIC_HEADER.unpack_from(d, 0)
        if sig.split(b"\0", 1)[0] != SIGNATURE:
            raise LvxFormatError(self.path, 0, f"signature {sig!r} is not 'livox_tech'")
        if magic != MAGIC:
            raise LvxFormatError(self.path, 20, f"magic 0x{magic:08X} is not 0x{MAGIC:08X}")
        self.version = tuple(ver)
        if self.version[0] != 1 or self.version[1] != 1:
            raise LvxFormatError(self.path, 16, f"version {self.version} is not LVX v1 (1.1.x)")
        self.frame_duration_ms, n_dev = PRIVATE_HEADER.unpack_from(d, PUBLIC_HEADER.size)
        off = PUBLIC_HEADER.size + PRIVATE_HEADER.size
        if len(d) < off + n_dev * DEVICE_INFO.size:
            raise LvxFormatError(self.path, off, f"truncated device info for {n_dev} devices")
        self.devices = [LvxDevice.unpack(d[off + i * DEVICE_INFO.size: off + (i + 1) * DEVICE_INFO.size])
                        for i in range(n_dev)]
        self.data_offset = off + n_dev * DEVICE_INFO.size
        self.errors: Counter[str] = Counter()

    def frames(self) -> Iterator[tuple[int, list[tuple[int, bytes]]]]:
        """Yield ``(frame_index, [(device_index, datagram), ...])`` in file order.

        A file that breaks off inside a frame (a recording cut short) yields the whole packages of
        that frame that are in the file, then raises :class:`LvxFormatError` at the frame's offset;
        so does a file that ends inside a frame header. A frame header whose offsets make no sense
        raises at once: nothing after it can be found.
        """
        d = self._data
        off = self.data_offset
        while off + FRAME_HEADER.size <= len(d):
            cur, nxt, index = FRAME_HEADER.unpack_from(d, off)
            if cur != off or nxt <= cur + FRAME_HEADER.size:
                self.errors["bad_frame_header"] += 1
                raise LvxFormatError(self.path, off, f"frame header offsets {cur} -> {nxt} do not fit the file")
            cut = nxt > len(d)
            end = min(nxt, len(d))
            pos = off + FRAME_HEADER.size
            pkgs = []
            while pos < end:
                if pos + 1 + PACKET_HEADER_LEN > end:
                    self.errors["truncated_package"] += 1
                    break
                n = _datagram_len(d[pos + 1 + 9])
                if n is None or pos + 1 + n > end:
                    self.errors["unknown_data_type" if n is None else "truncated_package"] += 1
                    break
                pkgs.append((d[pos], d[pos + 1: pos + 1 + n]))
                pos += 1 + n
            yield index, pkgs
            if cut:
                self.errors["truncated_file"] += 1
                raise LvxFormatError(self.path, off, f"file ends at byte {len(d)} inside frame {index} "
                                                     f"(its header says it ends at byte {nxt})")
            off = nxt
        if off != len(d):
            self.errors["truncated_file"] += 1
            raise LvxFormatError(self.path, off, f"file ends inside a frame header ({len(d) - off} of "
                                                 f"{FRAME_HEADER.size} bytes)")

    def packets(self) -> Iterator[tuple[int, bytes]]:
        """Yield ``(device_index, datagram)`` for every package of every frame."""
        for _, pkgs in self.frames():
            yield from pkgs


# --------------------------------------------------------------------------- sources


class PacketSource(Protocol):
    """Anything that yields ``(datagram, host_receive_ns)``; ``stop`` ends a blocking source."""

    def packets(self) -> Iterator[tuple[bytes, int]]: ...

    def stop(self) -> None: ...


class MemorySource:
    """Packets from a list: ``(datagram, host_ns)`` pairs, or bare datagrams stamped 1 ms apart."""

    def __init__(self, items: Iterable[bytes | tuple[bytes, int]], host0_ns: int | None = None):
        self._items = list(items)
        self._host0 = time.time_ns() if host0_ns is None else host0_ns

    def packets(self) -> Iterator[tuple[bytes, int]]:
        for i, item in enumerate(self._items):
            if isinstance(item, tuple):
                yield item
            else:
                yield item, self._host0 + i * 1_000_000

    def stop(self) -> None:
        pass


class LvxSource:
    """Replay the packets of a .lvx file.

    ``realtime=True`` paces packets by their device stamps and stamps each with the host clock
    when it is emitted, like a live sensor. ``realtime=False`` runs as fast as possible and
    stamps each packet ``first host time + (its device time - first device time) + packet
    duration``, i.e. as if it had arrived without delay. ``loop`` restarts at the end (for
    demos); device stamps keep increasing across loops so the stream looks continuous.

    A file that breaks off (:meth:`LvxReader.frames`) is replayed up to the break: the error is
    kept in ``error`` and handed to ``on_error`` once, and the replay ends there (or, with
    ``loop``, starts again from the top), so a recording cut short is still a recording.
    """

    def __init__(self, path: str | Path, *, realtime: bool = True, loop: bool = False, device_index: int | None = None,
                 stop_event: threading.Event | None = None,
                 on_error: Callable[[LvxFormatError], object] | None = None):
        self.reader = LvxReader(path)
        self.realtime = realtime
        self.loop = loop
        self.device_index = device_index
        self._stop = stop_event if stop_event is not None else threading.Event()
        self.error: LvxFormatError | None = None
        self._on_error = on_error

    def _readable(self) -> Iterator[tuple[int, bytes]]:
        """The reader's packets up to the first format error, which is kept and reported once."""
        try:
            yield from self.reader.packets()
        except LvxFormatError as exc:
            if self.error is None:
                self.error = exc
                if self._on_error is not None:
                    self._on_error(exc)

    def stop(self) -> None:
        self._stop.set()

    def packets(self) -> Iterator[tuple[bytes, int]]:
        host0 = time.time_ns()
        mono0 = time.monotonic_ns()
        prev: int | None = None  # the previous packet's (shifted) device stamp
        rel = 0  # replay time since the first packet: device time, continued across clock resets
        shift = 0
        while not self._stop.is_set():
            first = last = None
            rel_first: int | None = None  # the replay time of the pass's first packet
            for idx, raw in self._readable():
                if self._stop.is_set():
                    return
                if self.device_index is not None and idx != self.device_index:
                    continue
                try:
                    stamp = decode_timestamp(raw[8], raw[10:18])
                except ValueError:
                    continue  # the pipeline's decoder counts it; pacing just skips it
                # GPS stamps are dates and PPS ones restart every second: neither is shifted
                if shift and raw[8] not in (TimestampType.GPS, TimestampType.PPS):
                    raw = raw[:10] + struct.pack("<Q", stamp + shift) + raw[18:]
                first = stamp if first is None else first
                last = stamp
                stamp += shift
                if prev is not None:
                    step = stamp - prev
                    # a recording across a sensor reboot or clock step: its device clock starts
                    # over, the replay goes on a packet later (everything after it came at once)
                    rel += step if -_REPLAY_BACK_NS <= step <= _REPLAY_JUMP_NS else 1_000_000
                prev = stamp
                rel_first = rel if rel_first is None else rel_first
                # a packet leaves when its last point is measured: (n - 1) intervals after its stamp
                dur = (POINTS_PER_PACKET.get(raw[9], 100) - 1) * MID40_POINT_INTERVAL_NS
                if self.realtime:
                    wait = (mono0 + rel + dur - time.monotonic_ns()) / 1e9
                    if wait > 0 and self._stop.wait(wait):
                        return
                    yield raw, time.time_ns()
                else:
                    yield raw, host0 + rel + dur
            if not self.loop or last is None or rel_first is None:
                return
            # the next pass continues the device clock one packet after this pass ended: by the
            # pass's replay time, which only grows (its stamps may not: a reboot, PPS seconds)
            shift += rel - rel_first + 1_000_000
