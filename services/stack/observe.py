"""Listen to a running stack: objects, simulator truth, statuses; score positions against truth."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from shared import keys
from shared.schemas import Objects, SimTruth


@dataclass
class PlantScore:
    """Every located observation of one simulated plant."""

    truth_top: list[np.ndarray] = field(default_factory=list)
    measured: list[np.ndarray] = field(default_factory=list)
    stage: float = 0.0

    def errors_mm(self) -> np.ndarray:
        return (np.array(self.measured) - np.array(self.truth_top)) * 1000.0


class Observer:
    """Collects Objects and SimTruth from the bus; matches each object to the nearest true plant.

    Each object is matched to the truth message nearest in time (the simulator publishes truth per
    camera frame) and, within it, to the plant whose top is nearest to the measured position (within
    ``gate_m``); objects with no plant within the gate are counted as unmatched.
    """

    def __init__(self, bus, robot: str, gate_m: float = 0.15, warmup_s: float = 0.0):
        self.robot = robot
        self.gate_m = gate_m
        self.t0 = time.monotonic()
        self.warmup_s = warmup_s
        self._lock = threading.Lock()
        self.truth: dict[int, SimTruth] = {}
        self.frames = 0
        self.frame_times: list[float] = []
        self.latency_ms: list[float] = []
        self.n_objects = 0
        self.n_no_range = 0
        self.unmatched = 0
        self.plants: dict[int, PlantScore] = defaultdict(PlantScore)
        self._pending: list[tuple[Objects, int]] = []
        bus.subscribe(keys.all_objects(robot), Objects, self._on_objects, mode="fifo", depth=256, name="objects")
        bus.subscribe(keys.sim_truth(robot), SimTruth, self._on_truth, mode="fifo", depth=256, name="truth")

    def _on_truth(self, msg: SimTruth) -> None:
        with self._lock:
            self.truth[msg.header.stamp_ns] = msg
            if len(self.truth) > 600:
                for k in sorted(self.truth)[:100]:
                    del self.truth[k]

    def _on_objects(self, msg: Objects) -> None:
        now = time.time_ns()
        if time.monotonic() - self.t0 < self.warmup_s:
            return
        with self._lock:
            self.frames += 1
            self.frame_times.append(time.monotonic())
            if msg.cloud_end_ns:
                self.latency_ms.append((now - msg.cloud_end_ns) / 1e6)
            self._pending.append((msg, now))

    def score(self) -> None:
        """Match what arrived so far (truth may arrive after the objects it belongs to)."""
        with self._lock:
            pending, self._pending = self._pending, []
            stamps = np.array(sorted(self.truth), dtype=np.int64)
            truths = dict(self.truth)
        for msg, _ in pending:
            for obj in msg.objects:
                self.n_objects += 1
                if obj.status != "ok" or obj.position_lidar is None:
                    self.n_no_range += 1
                    continue
                if not len(stamps):
                    self.unmatched += 1
                    continue
                i = int(np.argmin(np.abs(stamps - msg.header.stamp_ns)))
                truth = truths[int(stamps[i])]
                plants = [p for p in truth.plants if p.kind == "cabbage"]
                if not plants:
                    self.unmatched += 1
                    continue
                pos = np.array(obj.position_lidar)
                tops = np.array([p.top_lidar for p in plants])
                d = np.linalg.norm(tops - pos, axis=1)
                j = int(np.argmin(d))
                if d[j] > self.gate_m:
                    self.unmatched += 1
                    continue
                sc = self.plants[plants[j].id]
                sc.truth_top.append(tops[j])
                sc.measured.append(pos)
                sc.stage = plants[j].stage

    def rate_hz(self) -> float:
        with self._lock:
            t = self.frame_times
            return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 2 and t[-1] > t[0] else 0.0
