"""The LiDAR core: datagram + receive time -> decoded packet -> host stamp -> frames (pure).

Every source (live UDP, .lvx replay, an in-memory list) feeds :meth:`LidarPipeline.process`
with the raw datagram and its host receive time; the service only moves the frames it returns
onto the bus.
"""

from __future__ import annotations

from collections import Counter

from .clock import MinDelayClock
from .frames import Frame, FrameAssembler
from .protocol import MID40_POINT_INTERVAL_NS, POINTS_PER_PACKET, CountingDecoder, StatusCode

_MAX_STAMP_NS = 2**63 - 10**12  # room for a frame's point offsets in int64 nanoseconds
_MAX_HELD = 16  # packets held while the clock is suspect (it confirms a reset within jump_count)


class LidarPipeline:
    """Decode, convert the clock and assemble frames; bad datagrams are counted, never raised.

    ``min_latency_ns=None`` assumes a packet leaves the sensor when its last point is measured,
    i.e. removes that packet's duration from its delay before clock estimation: 990 us for the
    100-point types, 950 us for the 96-point ones, 470 us for the 48-record dual returns. A given
    value is taken as the fixed latency of every packet instead.
    """

    def __init__(
        self,
        period_ns: int = 100_000_000,
        point_interval_ns: int = MID40_POINT_INTERVAL_NS,
        min_latency_ns: int | None = None,
        keep_no_returns: bool = False,
        clock: MinDelayClock | None = None,
    ) -> None:
        # per data type: how long after its first point a packet can leave (its last point)
        self._duration_ns = ({dt: (n - 1) * point_interval_ns for dt, n in POINTS_PER_PACKET.items()}
                             if min_latency_ns is None else {})
        self.decoder = CountingDecoder()
        self.clock = clock if clock is not None else MinDelayClock(min_latency_ns=min_latency_ns or 0)
        self.assembler = FrameAssembler(period_ns, point_interval_ns, keep_no_returns)
        self.status = StatusCode(0)
        self.status_changes = 0
        self.sources: Counter[str] = Counter()
        self.stamps_out_of_range = 0
        self._held: list = []  # (packet, stamp, unwrapped device stamp) converted while the clock was suspect
        self._held_resets = 0
        self.restamped = 0  # packets held across a clock reset and stamped on its new line
        self._connection: int | None = None  # the source's connection count at the last packet
        self.reconnects = 0

    def process(self, datagram: bytes, host_ns: int, connection: int | None = None) -> list[Frame]:
        """One datagram from the data port and its receive time; returns completed frames.

        ``connection``: how many times a live source has connected to its sensor so far (None for
        a replay); a datagram of a later connection than the last one's first calls `reconnected`.
        """
        if connection is not None and connection != self._connection:
            again = self._connection is not None
            self._connection = connection
            if again:
                return self.reconnected() + self.process(datagram, host_ns, connection)
        pkt = self.decoder.decode(datagram)
        if pkt is None:
            return []
        if pkt.status.raw != self.status.raw:
            self.status = pkt.status
            self.status_changes += 1
        clock = self.clock
        resets = clock.restarts
        stamp = clock.convert(pkt.timestamp_ns, host_ns - self._duration_ns.get(pkt.data_type, 0),
                              pkt.timestamp_type)
        if clock.suspect and len(self._held) < _MAX_HELD:
            # Stamped by the line a reset may replace: after a reboot the old line puts it seconds in
            # the past, after a device step forward seconds ahead, and one such frame restarted the
            # grid (a frame stamped in the past, an interval published twice). Held until the next
            # packets tell: re-stamped on the new line, or pushed as stamped (a late packet).
            if not self._held:
                self._held_resets = resets
            self._held.append((pkt, stamp, clock.device_ns))  # restamped from the unwrapped stamp
            return []
        if not self._held:
            return self._push(pkt, stamp)
        held, self._held = self._held, []
        if clock.restarts != self._held_resets:  # confirmed: a new line, and a new device cadence
            self.assembler.new_cadence()
            held = [(hp, clock.to_host(hd), hd) for hp, _, hd in held]
            self.restamped += len(held)
        out: list[Frame] = []
        for hp, hs, _ in [*held, (pkt, stamp, None)]:
            out += self._push(hp, hs)
        return out

    def _push(self, pkt, stamp: int) -> list[Frame]:
        if not (0 <= stamp < _MAX_STAMP_NS and 0 <= pkt.timestamp_ns < _MAX_STAMP_NS):
            # a device stamp of centuries (or a clock state it threw off): not representable as
            # int64 nanoseconds with its points' offsets, on either clock: decoded, but dropped and counted
            self.stamps_out_of_range += 1
            return []
        return self.assembler.push(pkt, stamp)

    def reconnected(self) -> list[Frame]:
        """The sensor connected again after a loss: the frame in progress is closed as it stands,
        and the clock line and the device cadence start over (a sensor that rebooted may run ahead
        of its old clock, and the time it was away is no packets lost)."""
        out = self.flush()
        if self.clock.samples:
            self.clock.reset()
        self.assembler.new_cadence()
        self.reconnects += 1
        return out

    def flush(self) -> list[Frame]:
        held, self._held = self._held, []
        out = [f for hp, hs, _ in held for f in self._push(hp, hs)]
        return out + self.assembler.flush()

    def counters(self) -> dict[str, int]:
        """Everything counted so far, flat, for the status queryable."""
        s = self.assembler.stats
        out = {
            "packets": self.decoder.packets,
            "frames": s.frames,
            "packets_lost": s.packets_lost,
            "packets_duplicate": s.packets_duplicate,
            "packets_dropped": s.packets_dropped,
            "frame_restarts": s.restarts,
            "reordered": s.reordered,
            "clock_jumps": s.clock_jumps,
            "late_points": s.late_points,
            "no_returns": s.no_returns,
            "clock_resets": self.clock.resets,
            "clock_relearns": self.clock.relearns,
            "stamps_out_of_range": self.stamps_out_of_range,
            "restamped": self.restamped,
            "reconnects": self.reconnects,
        }
        out.update({f"bad_packet.{k}": v for k, v in self.decoder.errors.items()})
        return out
