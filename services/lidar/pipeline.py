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

    def process(self, datagram: bytes, host_ns: int) -> list[Frame]:
        """One datagram from the data port and its receive time; returns completed frames."""
        pkt = self.decoder.decode(datagram)
        if pkt is None:
            return []
        if pkt.status.raw != self.status.raw:
            self.status = pkt.status
            self.status_changes += 1
        stamp = self.clock.convert(pkt.timestamp_ns, host_ns - self._duration_ns.get(pkt.data_type, 0),
                                   pkt.timestamp_type)
        if not (0 <= stamp < _MAX_STAMP_NS and 0 <= pkt.timestamp_ns < _MAX_STAMP_NS):
            # a device stamp of centuries (or a clock state it threw off): not representable as
            # int64 nanoseconds with its points' offsets, on either clock: decoded, but dropped and counted
            self.stamps_out_of_range += 1
            return []
        return self.assembler.push(pkt, stamp)

    def flush(self) -> list[Frame]:
        return self.assembler.flush()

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
            "stamps_out_of_range": self.stamps_out_of_range,
        }
        out.update({f"bad_packet.{k}": v for k, v in self.decoder.errors.items()})
        return out
