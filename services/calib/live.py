"""The calibration tools' thin shell on the bus: collect views, clouds and synced frames live.

Each function takes a bus (:class:`shared.bus.ZenohBus`, or :class:`shared.fakebus.FakeBus` in
tests), subscribes to one key, hands every decoded message to a pure core (:mod:`.intrinsics`,
:class:`.cloud.CloudAccumulator`) on the subscription's worker thread, and returns when it has
enough or the time is up. Payloads that fail to decode are counted by the bus and skipped; what
was gathered before is kept.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from services.calib.cloud import CloudAccumulator
from services.calib.errors import CalibInputError
from services.calib.intrinsics import Board, CoverageSelector, ViewReport, detect_view
from shared.schemas import Image, ImageDecodeError, PointCloud, SyncedFrame

log = logging.getLogger("cabbage.calib")


NO_DATA_NOTE_S = 10.0  # while a live collection has received nothing, say so this often


def why_nothing(bus) -> str:
    """What to check when a key stays silent: the link itself, or whether anyone publishes on it."""
    endpoints = getattr(bus, "connect_endpoints", None)
    try:
        unlinked = bool(endpoints) and bus.links() == 0
    except Exception:  # noqa: BLE001 - a hint must not hide the error it explains
        unlinked = False
    if unlinked:
        return f"nothing answers at {', '.join(endpoints)} ({bus.connect_source})"
    if endpoints is not None and not endpoints:
        return "no endpoint to listen through: set CABBAGE_ZENOH_CONNECT to the robot's router or a peer"
    return "is the service that publishes it running, with this robot and camera/LiDAR name? (cabbage status)"


@dataclass
class ViewCollection:
    """What :func:`collect_views` saw: the kept views and counts of the rest by reason."""

    views: list[ViewReport]
    frames: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    repeated: int = 0
    coverage: dict[str, float] = field(default_factory=dict)


def collect_views(bus, key: str, board: Board, *, views: int = 25, timeout_s: float = 120.0,
                  min_distance: float = 0.2, stop: threading.Event | None = None, **detect_kw) -> ViewCollection:
    """Chessboard views from a live image stream, keeping only those that add coverage.

    Frames arrive latest-only (a slow detector skips frames rather than lagging behind). Returns
    after ``views`` views are kept, ``timeout_s`` passes or ``stop`` is set.
    """
    sel = CoverageSelector(board, min_distance)
    done = threading.Event()
    lock = threading.Lock()
    col = ViewCollection([])

    def on_image(msg: Image) -> None:
        if done.is_set():
            return
        try:
            frame = msg.to_bgr()
        except ImageDecodeError as exc:
            with lock:
                col.rejected["undecodable image"] = col.rejected.get("undecodable image", 0) + 1
            log.warning("%s: %s", key, exc)
            return
        rep = detect_view(frame, board, f"frame-{msg.header.seq}", **detect_kw)
        with lock:
            col.frames += 1
            if not rep.accepted:
                reason = (rep.reason or "").split(" (")[0]
                col.rejected[reason] = col.rejected.get(reason, 0) + 1
            elif sel.offer(rep):
                log.info("view %d kept (%s), coverage %s", len(sel.kept), rep.name,
                         {k: round(v, 2) for k, v in sel.coverage().items()})
                if len(sel.kept) >= views:
                    done.set()
            else:
                col.repeated += 1

    sub = bus.subscribe(key, Image, on_image, mode="latest", name="calib_image")
    try:
        start = time.monotonic()
        deadline, note_at = start + timeout_s, start + NO_DATA_NOTE_S
        while not done.is_set() and time.monotonic() < deadline and not (stop and stop.is_set()):
            done.wait(0.1)
            if time.monotonic() >= note_at and not col.frames:
                note_at += NO_DATA_NOTE_S
                log.warning("no image on %s after %.0f s: %s", key, time.monotonic() - start, why_nothing(bus))
    finally:
        done.set()
        sub.close()
    with lock:
        col.views = list(sel.kept)
        col.coverage = sel.coverage()
    return col


def accumulate_cloud(bus, key: str, *, seconds: float = 20.0, max_points: int = 6_000_000,
                     timeout_s: float | None = None, stop: threading.Event | None = None) -> CloudAccumulator:
    """Concatenate the point frames of a still scene for ``seconds`` after the first one arrives.

    Every frame counts (FIFO): a dropped frame would leave a hole in the rosette's coverage.
    Raises CalibInputError naming the key if nothing arrives within ``timeout_s`` (default
    ``seconds + 10``).
    """
    acc = CloudAccumulator(max_points)
    first = threading.Event()
    lock = threading.Lock()

    def on_cloud(msg: PointCloud) -> None:
        with lock:
            acc.add(msg.xyz)
        first.set()

    sub = bus.subscribe(key, PointCloud, on_cloud, mode="fifo", depth=64, name="calib_cloud")
    try:
        wait = seconds + 10.0 if timeout_s is None else timeout_s
        if not first.wait(wait):
            raise CalibInputError(key, f"no point cloud within {wait:g} s: {why_nothing(bus)}")
        end = time.monotonic() + seconds
        while time.monotonic() < end and not acc.full and not (stop and stop.is_set()):
            time.sleep(0.05)
    finally:
        sub.close()
    return acc


def latest_message(bus, key: str, schema, *, timeout_s: float = 10.0):
    """The first message of ``schema`` to arrive on ``key``; CalibInputError if none in time."""
    got: list = []
    ev = threading.Event()

    def on_msg(msg) -> None:
        if not ev.is_set():
            got.append(msg)
            ev.set()

    sub = bus.subscribe(key, schema, on_msg, mode="latest", name=f"calib_{schema.SCHEMA.lower()}")
    try:
        if not ev.wait(timeout_s):
            raise CalibInputError(key, f"no {schema.SCHEMA} within {timeout_s:g} s: {why_nothing(bus)}")
    finally:
        sub.close()
    return got[0]


def latest_frame(bus, key: str, *, timeout_s: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """(image BGR, cloud xyz) of the next synced frame on ``key``."""
    msg: SyncedFrame = latest_message(bus, key, SyncedFrame, timeout_s=timeout_s)
    try:
        return msg.image.to_bgr(), msg.cloud.xyz
    except ImageDecodeError as exc:
        raise CalibInputError(key, str(exc)) from exc
