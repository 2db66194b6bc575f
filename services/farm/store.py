"""The farm's object store: every located (or unlocated) plant of every robot, in one SQLite file.

Pure: takes decoded :class:`shared.schemas.Objects` messages with the key they came on, knows
nothing of Zenoh. One row per object in ``objects`` and one per received message in ``frames``
(so a frame that saw nothing still counts), written in one transaction per message.
"""

from __future__ import annotations

import math
import sqlite3
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

from shared import keys
from shared.schemas import Objects

SCHEMA_VERSION = 1

_DDL = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS frames (
    id INTEGER PRIMARY KEY,
    robot TEXT NOT NULL, cam TEXT NOT NULL,
    stamp_ns INTEGER NOT NULL,          -- header.stamp_ns: host time of the frame on the robot
    recv_ns INTEGER NOT NULL,           -- when the farm received it (farm clock)
    frame_id TEXT NOT NULL, seq INTEGER NOT NULL, sync_id INTEGER,
    n_detections INTEGER NOT NULL, unlocated INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS objects (
    id INTEGER PRIMARY KEY,
    frame INTEGER NOT NULL REFERENCES frames(id),
    robot TEXT NOT NULL, cam TEXT NOT NULL,
    stamp_ns INTEGER NOT NULL, frame_id TEXT NOT NULL, sync_id INTEGER,
    detection INTEGER NOT NULL,
    class_id INTEGER NOT NULL, class_name TEXT NOT NULL, score REAL NOT NULL,
    status TEXT NOT NULL,               -- ok | no-range | outside-image | bad-box
    x REAL, y REAL, z REAL,             -- position in the LiDAR frame, metres (NULL: no-range)
    cam_x REAL, cam_y REAL, cam_z REAL, -- position in the camera frame, metres
    range_m REAL,
    sigma_m REAL,                       -- uncertainty: standard error of the range, metres
    n_points INTEGER NOT NULL,
    head_size_m REAL,
    method TEXT NOT NULL,
    u0 REAL, v0 REAL, u1 REAL, v1 REAL  -- detection box, pixels
);
CREATE INDEX IF NOT EXISTS objects_robot_time ON objects (robot, stamp_ns);
CREATE INDEX IF NOT EXISTS frames_robot_time ON frames (robot, cam, stamp_ns);
"""


_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


class StoreError(ValueError):
    """A message the store cannot file (wrong key); names the key and the reason."""

    def __init__(self, key: str, reason: str):
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


class StoreValueError(StoreError):
    """A message whose values the file cannot hold (an integer beyond 64 bits); names the key."""


def parse_objects_key(key: str) -> tuple[str, str]:
    """``cabbage/<robot>/fusion/<cam>/objects`` -> (robot, cam). Raises :class:`StoreError`."""
    parts = str(key).split("/")
    if len(parts) != 5:
        raise StoreError(key, "not an objects key (cabbage/<robot>/fusion/<cam>/objects)")
    robot, cam = parts[1], parts[3]
    try:
        canonical = keys.objects(robot, cam)
    except keys.KeyError_ as exc:
        raise StoreError(key, str(exc)) from exc
    if canonical != key:
        raise StoreError(key, f"not an objects key (expected {canonical})")
    return robot, cam


@dataclass(frozen=True)
class StreamSummary:
    """What the farm holds for one robot camera."""

    robot: str
    cam: str
    frames: int
    objects: int
    located: int
    first_ns: int
    last_ns: int
    mean_score: float
    mean_sigma_mm: float | None
    rate_hz: float = 0.0  # frames per second over the last RATE_FRAMES frames filed (robot clock)


RATE_FRAMES = 50  # the frame rate is the recent one: idle gaps, restarts and a stamp from before the
# robot's clock was set stay out of it once 50 frames have come since


def _rate(stamps) -> float:
    """Frames per second of the stamps (ns) of consecutive frames, in any order."""
    if len(stamps) < 2:
        return 0.0
    span = (max(stamps) - min(stamps)) / 1e9
    return (len(stamps) - 1) / span if span > 0 else 0.0


@dataclass
class _Totals:
    """Running totals of one robot camera (what the live summary shows, without a table scan)."""

    frames: int = 0
    objects: int = 0
    located: int = 0
    first_ns: int = 0
    last_ns: int = 0
    score_sum: float = 0.0
    sigma_sum: float = 0.0
    sigma_n: int = 0
    recent: deque = field(default_factory=lambda: deque(maxlen=RATE_FRAMES))  # stamps of the last frames filed

    def summary(self, robot: str, cam: str) -> StreamSummary:
        return StreamSummary(robot=robot, cam=cam, frames=self.frames, objects=self.objects, located=self.located,
                             first_ns=self.first_ns, last_ns=self.last_ns,
                             mean_score=self.score_sum / self.objects if self.objects else 0.0,
                             mean_sigma_mm=1000.0 * self.sigma_sum / self.sigma_n if self.sigma_n else None,
                             rate_hz=_rate(self.recent))


class ObjectStore:
    """SQLite store of fusion results. ``with ObjectStore(path) as st: st.add(key, msg)``.

    Safe to share between the thread that files messages and one that shows the summary: calls are
    serialised by a lock, and the summary comes from running totals (loaded from the file at open),
    so a live view costs nothing however large the file grows.
    """

    def __init__(self, path: str | Path = ":memory:", synchronous: str = "NORMAL"):
        self.path = str(path)
        if synchronous.upper() not in ("OFF", "NORMAL", "FULL", "EXTRA"):
            raise StoreError(self.path, f"synchronous={synchronous!r}: not an SQLite synchronous mode")
        self._lock = threading.Lock()
        # The farm writes from its subscription worker and reads from the display thread. A file
        # another program holds is waited for 0.2 s a try (the farm tries again, a minute long,
        # without holding the lock the live view needs).
        self._db = sqlite3.connect(self.path, timeout=0.2, check_same_thread=False, isolation_level=None)
        try:
            self._open(synchronous.upper())
        except BaseException:
            self._db.close()
            raise

    def _open(self, synchronous: str) -> None:
        # A file of another program, or of another version of this one, is refused before any
        # table is added to it.
        tables = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if tables and "meta" not in tables:
            raise StoreError(self.path, f"not a farm database (it holds tables {', '.join(sorted(tables))})")
        if "meta" in tables:
            row = self._db.execute("SELECT value FROM meta WHERE name='schema_version'").fetchone()
            if row is None or row[0] != str(SCHEMA_VERSION):
                raise StoreError(self.path, f"database schema v{row[0] if row else '?'}, this farm writes "
                                            f"v{SCHEMA_VERSION}")
        if self.path != ":memory:":
            self._db.execute("PRAGMA journal_mode=WAL")  # readers (sqlite3 CLI, dashboards) never block it
            # WAL + NORMAL: a crash of the farm loses nothing committed; a power cut may lose the last
            # few messages, never the file. `cabbage bench router` times both side by side (FULL syncs
            # the disk on every message: ~30x slower on our 2-core machine).
            self._db.execute(f"PRAGMA synchronous={synchronous}")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_DDL)
        self._db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        # a write at every open: a file this user may not write is refused here, not message by message
        self._db.execute("INSERT OR REPLACE INTO meta VALUES ('opened_ns', ?)", (str(time.time_ns()),))
        self._totals: dict[tuple[str, str], _Totals] = {}
        self._classes: dict[str, int] = {}
        for st in self.summary_from_db():
            t = self._totals[(st.robot, st.cam)] = _Totals(st.frames, st.objects, st.located, st.first_ns, st.last_ns)
            t.score_sum = st.mean_score * st.objects
            t.sigma_n = self._db.execute("SELECT COUNT(sigma_m) FROM objects WHERE robot=? AND cam=?",
                                         (st.robot, st.cam)).fetchone()[0]
            t.sigma_sum = (st.mean_sigma_mm or 0.0) / 1000.0 * t.sigma_n
            t.recent.extend(self._recent_stamps(st.robot, st.cam))
        self._classes = self._class_counts_from_db()

    def _recent_stamps(self, robot: str, cam: str) -> list[int]:
        return [r[0] for r in self._db.execute("SELECT stamp_ns FROM frames WHERE robot=? AND cam=? ORDER BY id DESC "
                                               "LIMIT ?", (robot, cam, RATE_FRAMES))][::-1]

    def add(self, key: str, msg: Objects, recv_ns: int | None = None) -> int:
        """File one Objects message received on ``key``; returns the number of object rows written."""
        robot, cam = parse_objects_key(key)
        h = msg.header
        recv_ns = time.time_ns() if recv_ns is None else recv_ns
        rows = []
        for o in msg.objects:
            p = o.position_lidar or (None, None, None)
            c = o.position_cam or (None, None, None)
            # NaN and inf are NULL in the file (SQLite keeps NaN as NULL, inf as inf, which AVG then
            # returns): every number a query sees is finite
            rows.append(tuple(None if type(v) is float and not math.isfinite(v) else v for v in (
                robot, cam, h.stamp_ns, h.frame_id, h.sync_id, o.detection, o.class_id, o.class_name,
                o.score, o.status, *p, *c, o.range_m, o.sigma_m, o.n_points, o.head_size_m, o.method, *o.box)))
        for v in (h.stamp_ns, h.seq, h.sync_id, msg.n_detections, msg.unlocated, *(x for r in rows for x in r)):
            if type(v) is int and not _INT64_MIN <= v <= _INT64_MAX:
                raise StoreValueError(key, f"the number {v} does not fit SQLite's 64-bit integers")
        with self._lock:
            with self._db:  # one transaction: a frame and its objects land together or not at all
                self._db.execute("BEGIN")
                cur = self._db.execute(
                    "INSERT INTO frames (robot, cam, stamp_ns, recv_ns, frame_id, seq, sync_id, n_detections, unlocated)"
                    " VALUES (?,?,?,?,?,?,?,?,?)",
                    (robot, cam, h.stamp_ns, recv_ns, h.frame_id, h.seq, h.sync_id, msg.n_detections, msg.unlocated))
                frame = cur.lastrowid
                self._db.executemany(
                    "INSERT INTO objects (frame, robot, cam, stamp_ns, frame_id, sync_id, detection, class_id, class_name,"
                    " score, status, x, y, z, cam_x, cam_y, cam_z, range_m, sigma_m, n_points, head_size_m, method,"
                    " u0, v0, u1, v1) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    [(frame, *r) for r in rows])
            self._count(robot, cam, msg)  # after the commit: totals count only what is filed
        return len(rows)

    def _count(self, robot: str, cam: str, msg: Objects) -> None:
        t = self._totals.get((robot, cam))
        if t is None:
            t = self._totals[(robot, cam)] = _Totals(first_ns=msg.header.stamp_ns, last_ns=msg.header.stamp_ns)
        t.frames += 1
        t.recent.append(msg.header.stamp_ns)
        t.first_ns = min(t.first_ns, msg.header.stamp_ns)
        t.last_ns = max(t.last_ns, msg.header.stamp_ns)
        for o in msg.objects:
            t.objects += 1
            t.located += o.status == "ok"
            if math.isfinite(o.score):  # SQLite keeps NaN as NULL, which AVG leaves out: so do these
                t.score_sum += o.score
            if o.sigma_m is not None and math.isfinite(o.sigma_m):
                t.sigma_sum += o.sigma_m
                t.sigma_n += 1
            self._classes[o.class_name] = self._classes.get(o.class_name, 0) + 1

    def summary(self) -> list[StreamSummary]:
        """One line per robot camera, ordered by robot and camera (from the running totals)."""
        with self._lock:
            return [t.summary(r, c) for (r, c), t in sorted(self._totals.items())]

    def summary_from_db(self) -> list[StreamSummary]:
        """:meth:`summary` computed from the file (a full scan: for checks and reports, not live views)."""
        q = """
            SELECT f.robot, f.cam, COUNT(*), MIN(f.stamp_ns), MAX(f.stamp_ns),
                   COALESCE(SUM(o.n), 0), COALESCE(SUM(o.located), 0), o2.mean_score, o2.mean_sigma
            FROM frames f
            LEFT JOIN (SELECT frame, COUNT(*) n, SUM(status = 'ok') located FROM objects GROUP BY frame) o
                   ON o.frame = f.id
            LEFT JOIN (SELECT robot, cam, AVG(score) mean_score, AVG(sigma_m) mean_sigma FROM objects
                       GROUP BY robot, cam) o2 ON o2.robot = f.robot AND o2.cam = f.cam
            GROUP BY f.robot, f.cam ORDER BY f.robot, f.cam
        """
        return [StreamSummary(robot=r, cam=c, frames=n, first_ns=t0, last_ns=t1, objects=no, located=nl,
                              mean_score=float(ms or 0.0), mean_sigma_mm=None if sg is None else sg * 1000.0,
                              rate_hz=_rate(self._recent_stamps(r, c)))
                for r, c, n, t0, t1, no, nl, ms, sg in self._db.execute(q).fetchall()]

    def class_counts(self) -> dict[str, int]:
        """Objects per class name over everything stored."""
        with self._lock:
            return dict(sorted(self._classes.items()))

    def _class_counts_from_db(self) -> dict[str, int]:
        return dict(self._db.execute("SELECT class_name, COUNT(*) FROM objects GROUP BY class_name ORDER BY 1"))

    def objects(self, robot: str | None = None, limit: int | None = None) -> list[dict]:
        """Stored object rows as dicts (newest last), optionally of one robot."""
        sql = "SELECT * FROM objects" + (" WHERE robot = ?" if robot else "") + " ORDER BY id"
        if limit is not None:
            sql += f" LIMIT {int(limit)}"
        with self._lock:
            cur = self._db.execute(sql, (robot,) if robot else ())
            names = [d[0] for d in cur.description]
            return [dict(zip(names, row)) for row in cur]

    def counts(self) -> tuple[int, int]:
        """(frames, objects) stored."""
        with self._lock:
            return (sum(t.frames for t in self._totals.values()), sum(t.objects for t in self._totals.values()))

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
