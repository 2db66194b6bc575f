"""Frame assembly: decoded point packets -> fixed-period frames on host time (pure).

A packet's first point has a host-clock stamp (from :mod:`.clock`); point *k* of the packet
was measured ``k * point_interval_ns`` later. Frames are the half-open host-time intervals
``[n * period, (n + 1) * period)``; a packet that straddles a boundary is split point by point.
Work per packet is a few list appends; conversion to metres happens once per frame on the
concatenated points, so there is no Python loop over points.

Lost packets are gaps in the device-time cadence: consecutive Mid-40 packets are exactly one
packet duration (100 points x 10 us = 1 ms) apart on the device clock. The last few gaps are
remembered, so a packet that arrives late takes its loss back (it counts as reordered); a packet
with the device stamp of one already taken is a duplicate datagram, dropped and counted. PPS
stamps (type 4) restart at zero on each pulse and are unwrapped before this bookkeeping. Device
time that steps back by more than ``backstep_ns`` (a PTP master's step, a PPS outage across a
pulse) is re-based after ``_BACK_RUN`` packets in a row, as a clock jump, rather than counting
every packet as reordered until the stamps pass the old ones.

Faults never grow memory: a packet more than ``restart_ns`` before the frame in progress, or
``_RESTART_RUN`` packets in a row more than a period before it, mean the host timeline restarted
(the host clock stepped back and the clock estimator re-based): what is pending is closed and the
frame grid restarts at the new time (``restarts``). At most
``max_pending`` packets are held; beyond that a packet is dropped and counted (``packets_dropped``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .protocol import (
    MID40_POINT_INTERVAL_NS,
    POINTS_PER_PACKET,
    PointPacket,
    PpsUnwrapper,
    TimestampType,
    to_cartesian,
)

_PPS = int(TimestampType.PPS)  # a plain int: compared once per packet
_RECENT = 64  # device stamps remembered to recognise duplicate datagrams (no fewer than _MISSING:
# a packet as late as one whose loss is taken back is recognised when it comes twice)
_MISSING = 32  # missing packets remembered, so that a late arrival takes its loss back
_RESTART_RUN = 3  # packets in a row over a period late: a step back, not reordering
_BACK_RUN = 3  # packets in a row over backstep_ns behind the newest: the device clock stepped back
_MISSING_GAP = 8  # gaps up to this many packets are remembered packet by packet; longer ones are outages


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
    packets: int = 0  # pushed, duplicates and drops included
    packets_lost: int = 0  # gaps in the device cadence, less those that arrived late
    reordered: int = 0
    clock_jumps: int = 0
    late_points: int = 0
    no_returns: int = 0
    frames: int = 0
    packets_duplicate: int = 0  # same device stamp as a packet already taken: dropped
    packets_dropped: int = 0  # pending list full (``max_pending``): dropped
    restarts: int = 0  # host timeline restarted (stamps far before the frame in progress)


class FrameAssembler:
    """Collects packets into frames of ``period_ns`` on host time.

    :meth:`push` takes a decoded packet and the host time of its first point and returns the
    frames it completed (usually none, one every ``period_ns``). :meth:`flush` closes the frame in
    progress. No-return points are dropped (and counted) unless ``keep_no_returns``.

    ``restart_ns`` (default 3 periods): a packet that far before the frame in progress restarts
    the frame grid (so do ``_RESTART_RUN`` in a row more than one period before it).
    ``max_pending`` (default twice the packets a frame can hold, plus 16): the most packets held
    at once. ``backstep_ns``: device time this far back for ``_BACK_RUN`` packets is re-based.
    """

    def __init__(
        self,
        period_ns: int = 100_000_000,
        point_interval_ns: int = MID40_POINT_INTERVAL_NS,
        keep_no_returns: bool = False,
        reboot_ns: int = 1_000_000_000,
        jump_ns: int = 10_000_000_000,
        backstep_ns: int = 100_000_000,
        restart_ns: int | None = None,
        max_pending: int | None = None,
    ) -> None:
        if not 0 < period_ns < 4_000_000_000:  # points' offsets from the frame start are uint32 ns
            raise ValueError(f"frame period must be positive and under 4 s, got {period_ns} ns")
        self.period_ns = int(period_ns)
        self.interval_ns = int(point_interval_ns)
        self.keep_no_returns = keep_no_returns
        self.reboot_ns = reboot_ns
        self.jump_ns = jump_ns
        self.backstep_ns = backstep_ns
        self.restart_ns = 3 * self.period_ns if restart_ns is None else int(restart_ns)
        if max_pending is None:
            shortest = min(POINTS_PER_PACKET.values()) * max(1, self.interval_ns)
            max_pending = 2 * (-(-self.period_ns // shortest)) + 16
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.max_pending = int(max_pending)
        self.stats = AssemblerStats()
        self._pending: list[_Pending] = []
        self._start: int | None = None
        self._lost_in_frame = 0
        self._last_device: int | None = None
        self._status = 0
        self._ts_type = 0
        self._recent: deque[int] = deque(maxlen=_RECENT)  # device stamps taken (unwrapped)
        self._missing: deque[tuple[int, int]] = deque(maxlen=_MISSING)  # (expected stamp, frames then)
        self._pps = PpsUnwrapper()
        self._back_run = 0  # consecutive packets over backstep_ns behind the newest device stamp
        self._late_run = 0  # consecutive packets more than a period before the frame in progress

    def push(self, pkt: PointPacket, host_ns: int) -> list[Frame]:
        """Add one packet (``host_ns``: host time of its first point); return completed frames."""
        n_fire = POINTS_PER_PACKET[pkt.data_type]
        dur = n_fire * self.interval_ns
        raw = pkt.timestamp_ns
        ts_type = pkt.timestamp_type
        stats = self.stats
        stats.packets += 1
        if ts_type == _PPS:
            if self._ts_type != _PPS:
                self._pps.reset()
            d = self._pps.unwrap(raw)
        else:
            d = raw
        last = self._last_device
        if last is not None and (ts_type != self._ts_type or d - last > self.jump_ns):
            # the device clock changed base (time sync acquired, mode switch): not packet loss
            stats.clock_jumps += 1
            last = None
        if last is None:
            self._last_device = d
            self._back_run = 0
            self._recent.clear()
            self._missing.clear()
        else:
            delta = d - last
            if delta > 0:
                gap = (delta + dur // 2) // dur - 1
                if gap > 0:
                    self._lost_in_frame += gap
                    stats.packets_lost += gap
                    if gap <= _MISSING_GAP:
                        self._missing.extend((last + k * dur, stats.frames) for k in range(1, gap + 1))
                self._last_device = d
                if self._back_run:
                    self._back_run = 0
            elif delta < -self.reboot_ns:
                self._last_device = d  # the device rebooted: a new cadence
                self._back_run = 0
                self._recent.clear()
                self._missing.clear()
            elif delta == 0 or d in self._recent:
                stats.packets_duplicate += 1
                return []
            elif delta < -self.backstep_ns and self._back_run + 1 >= _BACK_RUN:
                # the device clock stepped back: a new cadence, the run before this was not reordering
                stats.clock_jumps += 1
                stats.reordered -= self._back_run
                self._back_run = 0
                self._last_device = d
                self._recent.clear()
                self._missing.clear()
            else:
                if delta < -self.backstep_ns:
                    self._back_run += 1
                elif self._back_run:
                    self._back_run = 0
                stats.reordered += 1
                self._take_back(d, dur)
        self._recent.append(d)
        self._status = pkt.status.raw
        self._ts_type = ts_type
        last_ns = host_ns + (n_fire - 1) * self.interval_ns
        if self._start is None:
            self._start = host_ns - host_ns % self.period_ns
        out: list[Frame] = []
        if host_ns < self._start:
            early = self._start - host_ns
            self._late_run = self._late_run + 1 if early > self.period_ns else 0
            if early > self.restart_ns or self._late_run >= _RESTART_RUN:
                # far before the frame in progress: the host timeline restarted (its clock stepped
                # back). Close what is pending, start the grid again at the new time.
                stats.restarts += 1
                self._late_run = 0
                out.extend(self.flush())
                self._start = host_ns - host_ns % self.period_ns
            else:
                # arrived after the frame of its first point was closed (reordering): the points
                # before the current frame are lost, the rest still count
                stats.late_points += min(n_fire, -((host_ns - self._start) // self.interval_ns))
                if last_ns < self._start:
                    return out  # nothing of it is left for the frame in progress
        elif self._late_run:
            self._late_run = 0
        # packets far in the future (a gap in the stream) close the frame in progress first
        while host_ns >= self._start + self.period_ns:
            out.extend(self._close())
            if not self._pending:
                self._start = host_ns - host_ns % self.period_ns
        if len(self._pending) >= self.max_pending:
            stats.packets_dropped += 1
            return out
        self._pending.append(_Pending(pkt.points, pkt.data_type, host_ns, raw, last_ns))
        while last_ns >= self._start + self.period_ns:
            out.extend(self._close())
        return out

    def new_cadence(self) -> None:
        """The device clock was reset (its converter confirmed a reboot or a step): the next packet
        starts a new device cadence, and the stamps between the two are not packets lost."""
        if self._last_device is not None:
            self.stats.clock_jumps += 1
        self._last_device = None

    def _take_back(self, d: int, dur: int) -> None:
        """A late packet: if it was counted lost, it was not."""
        half = dur // 2
        for j, (expected, frames_then) in enumerate(self._missing):
            if abs(d - expected) <= half:
                del self._missing[j]
                self.stats.packets_lost -= 1
                if frames_then == self.stats.frames:  # its loss is in the frame still open
                    self._lost_in_frame -= 1
                return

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
        # several formats, or a packet that arrived after a later one: put the points in time order
        # (the frame's stamp is its earliest point; t_offset_ns must not wrap below it)
        if len(parts) > 1 or (t.size > 1 and bool(np.any(t[1:] < t[:-1]))):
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
