"""``window`` sync mode: the LiDAR points measured within +-W of an image's instant (or, with a
lead ``A`` of its own, from W before it to A after it).

A Mid-40 frame spans 100 ms; on a moving robot, the nearest whole frame mixes points from up to
100 ms away from the exposure. Instead, this keeps the last few clouds and, for each image stamp
``t``, cuts out the points whose per-point host time lies in ``[t - W, t + A)`` (``A`` = W unless
given), across cloud boundaries. The end is open, so windows of W + A = the image period tile the
stream: each point lands in exactly one. Pure: no bus, no clock; everything is driven by the stamps it is given.

What a cloud covers (:func:`frame_span`): ``header.stamp_ns`` is the first *kept* point, not the
frame's start (a frame whose first 30 ms had no returns is stamped 30 ms late), so
``stamp + period`` would claim time that belongs to the next frame. The lidar service assembles
frames on a fixed host-time grid, ``[n * period, (n + 1) * period)`` (:mod:`services.lidar.frames`):
with ``frames_on_grid`` (default) a cloud covers its grid slot, found from its stamp, when all its
points lie inside that slot; otherwise (or with ``frames_on_grid=False``, for a source not on such a
grid) only ``[first point, last point]`` is known, and the stretch to the next cloud counts as
covered only when the two meet within ``gap_tolerance_ns``.

The points after the image are what costs latency: an image waits for them, not for the ones
before it. Where fusion moves every point to the image's instant by odometry, which points it
gets no longer matters for motion, so ``[t - 75 ms, t + 25 ms)`` hands it the whole 10 Hz stream
(each point once) for the wait of ``+-25 ms``. Below, ``t + W`` stands for ``t + A``.

An image is answered once the newest cloud's span reaches ``t + W``, so a late image is answered
at once and an early one waits for the cloud that completes its window; every pending image is
checked, not only the oldest, so an out-of-order image does not hold covered ones back. A match is
``complete`` when the held clouds cover ``[t - W, t + W)`` without a hole: they reach back to
``t - W`` and consecutive spans meet within ``gap_tolerance_ns``. A frame lost on the bus is such a
hole: the match is still made, and counted (``incomplete``, and ``gap`` for a hole between held
clouds; ``cloud_gaps`` counts the holes themselves as clouds arrive). Images waiting longer than
``max_pending`` are given up on and counted.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from shared.schemas import Header, PointCloud


class WindowInputError(ValueError):
    """A cloud or image the window cannot use; names which and why."""

    def __init__(self, what: str, stamp_ns: Any, reason: str):
        self.what, self.stamp_ns, self.reason = what, stamp_ns, reason
        super().__init__(f"window sync: {what} stamp_ns={stamp_ns!r} rejected: {reason}")


class WindowMatch(NamedTuple):
    """An image and the points cut out for it."""

    image_stamp_ns: int  # the (offset-corrected) stamp the window is centred on
    image: Any
    cloud: PointCloud  # header.stamp_ns = window start; t_offset_ns from it
    n_clouds: int  # how many input clouds contributed points
    complete: bool  # True when the held clouds cover [t - W, t + A) without a hole (no data missing)


@dataclass
class _Held:
    stamp_ns: int  # header stamp (first kept point)
    start_ns: int  # span known to be covered: [start, end)
    end_ns: int
    times: np.ndarray  # int64 absolute host time of every point
    cloud: PointCloud


def frame_span(cloud: PointCloud, on_grid: bool = True, times: np.ndarray | None = None) -> tuple[int, int, bool]:
    """The host-time interval ``[start, end)`` ``cloud`` is known to cover, and whether it is a grid slot.

    The cloud's own ``frame_start_ns`` / ``frame_end_ns`` when it carries them (this stack's lidar
    service does), else inferred:
    On the grid (``on_grid`` and every point inside the slot ``[s - s % period, +period)`` of the
    stamp ``s``): that slot. Otherwise only the points' own span, ``[first, last + 1)`` (``[s, s)``
    for a cloud without points). ``times``: ``cloud.point_times_ns()`` if already computed.
    """
    s = cloud.header.stamp_ns
    n = len(cloud.t_offset_ns)
    if times is not None:
        last = int(times.max()) if n else None
    else:
        last = s + int(cloud.t_offset_ns.max()) if n else None
    fs, fe = cloud.frame_start_ns, cloud.frame_end_ns
    # the interval the source says it collected for, when its points lie in it (points outside
    # would be a source's bug: the inference below is then the safe answer)
    if fs is not None and fe is not None and fs <= s and (last is None or last < fe):
        return fs, fe, True
    p = cloud.period_ns
    if on_grid and p > 0:
        a = s - s % p
        if last is None or last < a + p:
            return a, a + p, True
    return s, (s if last is None else last + 1), False


def cut_window(clouds: list[PointCloud], center_ns: int, half_width_ns: int, seq: int = 0,
               times: list[np.ndarray] | None = None, ahead_ns: int | None = None) -> tuple[PointCloud, int]:
    """Points of ``clouds`` whose host time lies in ``[center - W, center + A)`` (``A``: ``ahead_ns``,
    by default W), merged in one cloud.

    The result's ``header.stamp_ns`` is ``center - W`` and its ``t_offset_ns`` count from there, so
    every kept point keeps its exact host time. ``times`` may give each cloud's
    ``point_times_ns()`` already computed. Returns the cloud and how many inputs contributed.
    """
    lo, hi = center_ns - half_width_ns, center_ns + (half_width_ns if ahead_ns is None else ahead_ns)
    parts = []
    for j, c in enumerate(clouds):
        t = times[j] if times is not None else c.point_times_ns()
        keep = (t >= lo) & (t < hi)
        if keep.any():
            parts.append((c, t, keep))
    frame_id = clouds[0].header.frame_id if clouds else "lidar"
    header = Header(stamp_ns=lo, frame_id=frame_id, seq=seq)
    if not parts:
        return PointCloud.empty(header, time_mode=clouds[0].time_mode if clouds else "host"), 0
    first = parts[0][0]
    times = np.concatenate([t[k] for _, t, k in parts])
    cloud = PointCloud(
        header=header,
        # Same host-to-device offset as the first contributing frame.
        device_stamp_ns=first.device_stamp_ns + (lo - first.header.stamp_ns),
        time_mode=first.time_mode,
        period_ns=hi - lo,
        xyz=np.concatenate([c.xyz[k] for c, _, k in parts]),
        reflectivity=np.concatenate([c.reflectivity[k] for c, _, k in parts]),
        tag=np.concatenate([c.tag[k] for c, _, k in parts]),
        t_offset_ns=(times - lo).astype(np.uint32),
        packets=sum(c.packets for c, _, _ in parts),
        packets_lost=sum(c.packets_lost for c, _, _ in parts),
    )
    return cloud, len(parts)


MAX_SPAN_NS = 2**32 - 1  # W + A at most: the cut cloud's t_offset_ns are uint32


@dataclass
class WindowSync:
    """Buffers clouds and pending images; emits ``WindowMatch`` when a window is covered.

    Args:
        half_width_ns: W; the window is ``[t - W, t + W)``.
        ahead_ns: A, the window's reach after the image when it differs from W: ``[t - W, t + A)``.
        max_clouds: clouds kept (bounded memory); older ones fall out.
        max_pending: images waiting for their window; beyond, the oldest is given up (counted).
        frames_on_grid: clouds are frames on the host-time grid ``[n * period, (n + 1) * period)``
            (what :mod:`services.lidar` publishes); a cloud that is not is counted
            (``clouds_off_grid``) and only its points' span is trusted.
        gap_tolerance_ns: consecutive clouds whose spans are at most this far apart are contiguous
            (2 ms: two Mid-40 packets); more is a hole (a lost frame, or a stretch without returns
            that only the grid could vouch for).
        restart_after: this many clouds in a row older than the newest held one restart the cloud
            buffer from the last of them (``restarts``): either that newest one was stamped in the
            future or the host clock stepped back, and refusing every later cloud would stop the
            stream for good. Fewer (a frame reordered on the way) are refused one by one.
    """

    half_width_ns: int
    ahead_ns: int | None = None
    max_clouds: int = 8
    max_pending: int = 8
    frames_on_grid: bool = True
    gap_tolerance_ns: int = 2_000_000
    restart_after: int = 3
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("images", "clouds", "matched", "incomplete", "gap", "unmatched_empty", "unmatched_overflow",
         "unmatched_stale", "clouds_out_of_order", "clouds_off_grid", "cloud_gaps",
         "clouds_duplicate", "images_duplicate", "restarts"), 0))

    def __post_init__(self) -> None:
        if self.ahead_ns is None:
            self.ahead_ns = self.half_width_ns
        # the cut cloud's per-point offsets from t - W are uint32 ns: W + A stays under 4.29 s
        if self.half_width_ns < 0 or self.ahead_ns < 0 or self.half_width_ns + self.ahead_ns > MAX_SPAN_NS:
            raise WindowInputError("config", None, f"half_width_ns={self.half_width_ns}, ahead_ns={self.ahead_ns}: "
                                   f"each must be >= 0 and the window they span under {MAX_SPAN_NS / 1e9:.2f} s")
        self._clouds: deque[_Held] = deque(maxlen=self.max_clouds)
        self._pending: deque[tuple[int, Any]] = deque()
        self._answered: deque[int] = deque(maxlen=32)  # stamps of the latest images answered
        self._seq = 0
        self._behind = 0  # clouds refused in a row as older than the newest held one

    def add_cloud(self, cloud: PointCloud) -> list[WindowMatch]:
        """Offer a LiDAR frame; return the images whose windows it completes."""
        stamp = cloud.header.stamp_ns
        if isinstance(stamp, bool) or not isinstance(stamp, int):
            raise WindowInputError("cloud", stamp, "stamp_ns must be an int (nanoseconds)")
        if any(h.stamp_ns == stamp and h.cloud.header.seq == cloud.header.seq for h in self._clouds):
            # the same frame again (a re-publish, a replay of the last few): its points would appear
            # twice in a window, and one older than the newest would count towards a restart
            self.counters["clouds_duplicate"] += 1
            return []
        if self._clouds and stamp < self._clouds[-1].stamp_ns:
            self._behind += 1
            if self._behind < self.restart_after:
                # A frame older than the newest one would break the coverage reasoning: refuse it.
                self.counters["clouds_out_of_order"] += 1
                raise WindowInputError("cloud", stamp,
                                       f"older than the newest held cloud ({self._clouds[-1].stamp_ns})")
            self.counters["restarts"] += 1
            self._clouds.clear()  # pending images stay: the clouds from here on may still cover them
        self._behind = 0
        self.counters["clouds"] += 1
        times = cloud.point_times_ns()
        start, end, on_grid = frame_span(cloud, self.frames_on_grid, times)
        if self.frames_on_grid and not on_grid:
            self.counters["clouds_off_grid"] += 1
        if self._clouds and start - self._clouds[-1].end_ns > self.gap_tolerance_ns:
            self.counters["cloud_gaps"] += 1
        self._clouds.append(_Held(stamp, start, end, times, cloud))
        return self._drain()

    def add_image(self, stamp_ns: int, image: Any = None) -> list[WindowMatch]:
        """Offer an image stamp (already offset-corrected); return what can be answered now."""
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int):
            raise WindowInputError("image", stamp_ns, "stamp_ns must be an int (nanoseconds)")
        if stamp_ns < self.half_width_ns:
            # its cut cloud would be stamped before 0 ns, which no message may carry: refused here,
            # as it would otherwise stay pending and fail every drain after it
            raise WindowInputError("image", stamp_ns, f"its window would start before 0 ns (W = "
                                   f"{self.half_width_ns} ns): a camera clock that was never set?")
        if stamp_ns in self._answered or any(stamp_ns == p for p, _ in self._pending):
            # the same image again (a republishing camera, a second path through a router): its
            # frame would be cut twice under one sync id
            self.counters["images_duplicate"] += 1
            return []
        self.counters["images"] += 1
        if self._clouds and stamp_ns + self.ahead_ns <= self._clouds[0].start_ns:
            # Its window ended before the oldest frame we still hold: those points are gone.
            self.counters["unmatched_stale"] += 1
            return []
        self._pending.append((stamp_ns, image))
        out = self._drain()
        while len(self._pending) > self.max_pending:
            self._pending.popleft()
            self.counters["unmatched_overflow"] += 1
        return out

    def pending(self) -> int:
        """Images waiting for their window to be covered."""
        return len(self._pending)

    def _runs(self) -> list[tuple[int, int]]:
        """The held clouds' spans merged where consecutive ones meet within the tolerance: O(clouds)."""
        runs: list[tuple[int, int]] = []
        for h in self._clouds:
            if runs and h.start_ns - runs[-1][1] <= self.gap_tolerance_ns:
                runs[-1] = (runs[-1][0], max(runs[-1][1], h.end_ns))
            else:
                runs.append((h.start_ns, h.end_ns))
        return runs

    def _drain(self) -> list[WindowMatch]:
        out: list[WindowMatch] = []
        if not self._clouds or not self._pending:
            return out
        covered_to = self._clouds[-1].end_ns  # exclusive: the newest cloud's span
        w, a = self.half_width_ns, self.ahead_ns
        if not any(stamp + a <= covered_to for stamp, _ in self._pending):
            return out
        runs = self._runs()
        waiting: deque[tuple[int, Any]] = deque()
        for stamp, image in self._pending:
            lo, hi = stamp - w, stamp + a
            if hi > covered_to:  # its window reaches past what is known: wait for the next cloud
                waiting.append((stamp, image))
                continue
            self._answered.append(stamp)
            held = [h for h in self._clouds if h.end_ns > lo and h.start_ns < hi]
            self._seq += 1
            cloud, n = cut_window([h.cloud for h in held], stamp, w, seq=self._seq, times=[h.times for h in held],
                                  ahead_ns=a)
            if n == 0:
                self.counters["unmatched_empty"] += 1
                continue
            complete = any(r0 <= lo and hi <= r1 for r0, r1 in runs)
            # A hole between two held runs inside the window (as opposed to the window reaching back
            # past the oldest cloud held): a frame lost on the way, or an unvouched stretch.
            gap = not complete and any(runs[k][1] < hi and runs[k + 1][0] > lo for k in range(len(runs) - 1))
            self.counters["matched"] += 1
            self.counters["incomplete"] += not complete
            self.counters["gap"] += gap
            out.append(WindowMatch(stamp, image, cloud, n, complete))
        self._pending = waiting
        return out
