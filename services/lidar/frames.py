"""Frame assembly: decoded point packets -> fixed-period frames on host time (pure).

A packet's first point has a host-clock stamp (from :mod:`.clock`); point *k* of the packet
was measured ``k * point_interval_ns`` later. Frames are the half-open host-time intervals
``[n * period, (n + 1) * period)``; a packet that straddles a boundary is split point by point.
Work per packet is a few list appends; conversion to metres happens once per frame on the
concatenated points, so there is no Python loop over points.

Lost packets are gaps in the device-time cadence: consecutive Mid-40 packets are exactly one
packet duration (100 points x 10 us = 1 ms) apart on the device clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .protocol import MID40_POINT_INTERVAL_NS, POINTS_PER_PACKET, PointPacket, to_cartesian


@dataclass(slots=True)
class Frame:
    """One assembled frame. ``t_offset_ns[i]`` is point *i*'s host time minus ``stamp_ns``."""

    stamp_ns: int  # host time of the first point
    device_stamp_ns: int  # the same instant on the device clock
    start_ns: int  # frame interval on host time
    end_ns: int
    xyz: np.ndarray  # (N,3) float32 metres
    reflectivity: np.ndarray  # (N,) uint8
    tag: np.ndarray  # (N,) uint8
    t_offset_ns: np.ndarray  # (N,) uint32
    packets: int
    packets_lost: int
    no_returns: int
    status_raw: int
    timestamp_type: int

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(slots=True)
class _Pending:
    points: np.ndarray
    data_type: int
    host_ns: int
    device_ns: int
    last_ns: int  # host time of the packet's last point


@dataclass(slots=True)
class AssemblerStats:
    packets: int = 0
    packets_lost: int = 0
    reordered: int = 0
    clock_jumps: int = 0
    late_points: int = 0
    no_returns: int = 0
    frames: int = 0


class FrameAssembler:
    """Collects packets into frames of ``period_ns`` on host time.

    :meth:`push` takes a decoded packet and the host time of its first point and returns the
    frames it completed (usually none, one every ``period_ns``). :meth:`flush` closes the frame in
    progress. No-return points are dropped (and counted) unless ``keep_no_returns``.
    """

    def __init__(
        self,
        period_ns: int = 100_000_000,
        point_interval_ns: int = MID40_POINT_INTERVAL_NS,
        keep_no_returns: bool = False,
        reboot_ns: int = 1_000_000_000,
        jump_ns: int = 10_000_000_000,
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"frame period must be positive, got {period_ns} ns")
        self.period_ns = int(period_ns)
        self.interval_ns = int(point_interval_ns)
        self.keep_no_returns = keep_no_returns
        self.reboot_ns = reboot_ns
        self.jump_ns = jump_ns
        self.stats = AssemblerStats()
        self._pending: list[_Pending] = []
        self._start: int | None = None
        self._lost_in_frame = 0
        self._last_device: int | None = None
        self._status = 0
        self._ts_type = 0

    def push(self, pkt: PointPacket, host_ns: int) -> list[Frame]:
        """Add one packet (``host_ns``: host time of its first point); return completed frames."""
        n_fire = POINTS_PER_PACKET[pkt.data_type]
        dur = n_fire * self.interval_ns
        d = pkt.timestamp_ns
        last = self._last_device
        if last is not None and (pkt.timestamp_type != self._ts_type or d - last > self.jump_ns):
            # the device clock changed base (time sync acquired, mode switch): not packet loss
            self.stats.clock_jumps += 1
            last = None
        if last is not None:
            delta = d - last
            if delta <= 0:
                if delta < -self.reboot_ns:
                    self._last_device = d
                else:
                    self.stats.reordered += 1
            else:
                gap = (delta + dur // 2) // dur - 1
                if gap > 0:
                    self._lost_in_frame += gap
                    self.stats.packets_lost += gap
                self._last_device = d
        else:
            self._last_device = d
        self.stats.packets += 1
        self._status = pkt.status.raw
        self._ts_type = pkt.timestamp_type
        last_ns = host_ns + (n_fire - 1) * self.interval_ns
        if self._start is None:
            self._start = host_ns - host_ns % self.period_ns
        out: list[Frame] = []
        if host_ns < self._start:
            # arrived after the frame of its first point was closed (reordering, a clock step):
            # the points before the current frame are lost, the rest still count
            self.stats.late_points += min(n_fire, -((host_ns - self._start) // self.interval_ns))
        # packets far in the future (a gap in the stream) close the frame in progress first
        while self._start is not None and host_ns >= self._start + self.period_ns:
            out.extend(self._close())
            if not self._pending:
                self._start = host_ns - host_ns % self.period_ns
        self._pending.append(_Pending(pkt.points, pkt.data_type, host_ns, d, last_ns))
        while last_ns >= self._start + self.period_ns:
            out.extend(self._close())
        return out

    def flush(self) -> list[Frame]:
        """Close the frame in progress (end of a file or of a stream)."""
        if not self._pending:
            return []
        frames = self._close()
        self._pending.clear()
        return frames

    def _close(self) -> list[Frame]:
        start = self._start
        assert start is not None
        end = start + self.period_ns
        self._start = end
        pending = self._pending
        if not pending:
            return []
        frame = self._build(pending, start, end)
        # keep only what reaches into the next frame
        self._pending = [p for p in pending if p.last_ns >= end]
        return [frame] if frame is not None else []

    def _build(self, pending: list[_Pending], start: int, end: int) -> Frame | None:
        groups: dict[int, list[_Pending]] = {}
        for p in pending:
            groups.setdefault(p.data_type, []).append(p)
        parts = []
        for data_type, items in groups.items():
            pts = np.concatenate([p.points for p in items]) if len(items) > 1 else items[0].points
            c = to_cartesian(pts, data_type)
            per = 2 if data_type in (4, 5) else 1
            n_rec = POINTS_PER_PACKET[data_type]
            host0 = np.repeat(np.fromiter((p.host_ns for p in items), np.int64, len(items)), n_rec * per)
            dev0 = np.repeat(np.fromiter((p.device_ns for p in items), np.int64, len(items)), n_rec * per)
            dt = c.index.astype(np.int64) * self.interval_ns
            t = host0 + dt
            sel = (t >= start) & (t < end)
            if not self.keep_no_returns:
                nr = sel & ~c.valid
                n_nr = int(np.count_nonzero(nr))
                self.stats.no_returns += n_nr
                sel &= c.valid
            else:
                n_nr = int(np.count_nonzero(sel & ~c.valid))
            parts.append((t[sel], (dev0 + dt)[sel], c.xyz[sel], c.reflectivity[sel], c.tag[sel], n_nr))
        t = np.concatenate([p[0] for p in parts])
        packets = sum(1 for p in pending if start <= p.host_ns < end)
        if t.size == 0 and packets == 0:
            return None
        dev = np.concatenate([p[1] for p in parts])
        xyz = np.concatenate([p[2] for p in parts])
        refl = np.concatenate([p[3] for p in parts])
        tag = np.concatenate([p[4] for p in parts])
        if len(parts) > 1:
            order = np.argsort(t, kind="stable")
            t, dev, xyz, refl, tag = t[order], dev[order], xyz[order], refl[order], tag[order]
        if t.size:
            stamp, dstamp = int(t[0]), int(dev[0])
        else:
            stamp, dstamp = start, pending[0].device_ns
        lost = self._lost_in_frame
        self._lost_in_frame = 0
        self.stats.frames += 1
        return Frame(
            stamp_ns=stamp,
            device_stamp_ns=dstamp,
            start_ns=start,
            end_ns=end,
            xyz=np.ascontiguousarray(xyz, dtype=np.float32),
            reflectivity=np.ascontiguousarray(refl, dtype=np.uint8),
            tag=np.ascontiguousarray(tag, dtype=np.uint8),
            t_offset_ns=(t - stamp).astype(np.uint32),
            packets=packets,
            packets_lost=lost,
            no_returns=sum(p[5] for p in parts),
            status_raw=self._status,
            timestamp_type=self._ts_type,
        )
