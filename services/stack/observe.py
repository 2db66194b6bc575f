"""Listen to a running stack: objects, simulator truth, statuses; score positions against truth."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from shared import keys
from shared.schemas import Objects, SimTruth

MAX_PENDING = 3000  # object messages waiting for their truth: five minutes at 10 Hz


@dataclass
class PlantScore:
    """Every located observation of one simulated plant (truth: the camera ray through its true box
    centre meeting its surface, as the simulator reports it)."""

    truth: list[np.ndarray] = field(default_factory=list)
    measured: list[np.ndarray] = field(default_factory=list)
    slope: list[float] = field(default_factory=list)  # the truth's mm per pixel of box centre (PlantTruth)
    sigma: list[float] = field(default_factory=list)  # the sigma_m fusion published with each, mm (inf: none)
    stage: float = 0.0

    def errors_mm(self) -> np.ndarray:
        return (np.array(self.measured) - np.array(self.truth)) * 1000.0


@dataclass(frozen=True, slots=True)
class TruthFrame:
    """The cabbages of one SimTruth message that their camera ray meets, as arrays.

    The observer keeps a minute of truth; as messages (a model, a dict and tuples per plant) that
    was tens of thousands of objects for the cyclic collector to walk, in 35-140 ms passes every 7 s
    (`cabbage bench stack`), in the process that stamps each Objects arrival: every pass read as the
    stack's latency. As arrays the passes took 2-3 ms.
    """

    ids: np.ndarray  # (n,) plant ids
    hits: np.ndarray  # (n, 3) the ray hit in the LiDAR frame, m
    stage: np.ndarray  # (n,)
    slope: np.ndarray  # (n,) mm per px of box centre; inf where the message has none

    @classmethod
    def of(cls, msg: SimTruth) -> TruthFrame:
        ps = [p for p in msg.plants if p.kind == "cabbage" and p.ray_hit_lidar is not None]
        return cls(ids=np.array([p.id for p in ps], np.int64),
                   hits=np.array([p.ray_hit_lidar for p in ps], float).reshape(-1, 3),
                   stage=np.array([p.stage for p in ps], float),
                   slope=np.array([np.inf if p.ray_hit_mm_per_px is None else p.ray_hit_mm_per_px for p in ps], float))


class Observer:
    """Collects Objects and SimTruth from the bus; matches each object to the nearest true plant.

    Truth is interpolated to each object's frame stamp between the simulator's truth messages; an
    object is matched to the plant whose ray hit is nearest to its measured position (within
    ``gate_m``); objects with no plant within the gate are counted as unmatched.
    """

    def __init__(self, bus, robot: str, gate_m: float = 0.05, warmup_s: float = 0.0, sim_url: str | None = None):
        self.robot = robot
        # With the scene at hand, each position is also scored against the ray through the
        # *detected* box centre: the fusion's own error, without the detector's box error.
        self.sim = self.K = None
        if sim_url:
            from services.sim.camera import parse_sim_url, shared_sim

            cfg, opts = parse_sim_url(sim_url)
            self.sim = shared_sim(cfg, opts["start_ns"])
            K = cfg.rig.intrinsics
            self.K = K.scaled(opts["scale"]) if opts["scale"] != 1 else K
        self.fusion_err_mm: list[np.ndarray] = []
        self.gate_m = gate_m
        self.t0 = time.monotonic()
        self.warmup_s = warmup_s
        self.closed_at: float | None = None  # monotonic time of close(): later objects are not counted
        self._lock = threading.Lock()
        self.truth_msgs: dict[int, TruthFrame] = {}
        self.frames = 0
        self.frame_times: list[float] = []
        self.latency_ms: list[float] = []
        self.n_objects = 0
        self.n_no_range = 0
        # of those, the ones whose box-centre ray leaves the Mid-40's circular field of view (known
        # with the scene at hand): the camera's 49 x 39 degree view overhangs its 38.4 degree circle
        self.n_no_range_outside_fov = 0
        self.unmatched = 0
        self.plants: dict[int, PlantScore] = defaultdict(PlantScore)
        self._pending: list[tuple[Objects, int]] = []
        self.unscored = 0  # object messages dropped unscored, no truth having come for them
        bus.subscribe(keys.all_objects(robot), Objects, self._on_objects, mode="fifo", depth=256, name="objects")
        bus.subscribe(keys.sim_truth(robot), SimTruth, self._on_truth, mode="fifo", depth=256, name="truth")

    def _on_truth(self, msg: SimTruth) -> None:
        with self._lock:
            self.truth_msgs[msg.header.stamp_ns] = TruthFrame.of(msg)
            if len(self.truth_msgs) > 600:
                for k in sorted(self.truth_msgs)[:100]:
                    del self.truth_msgs[k]

    def close(self) -> None:
        """End the measured window: objects arriving later (while the caller asks every service
        for its status, or stops the stack) are not counted; those already received still score."""
        self.closed_at = time.monotonic()

    @property
    def closed(self) -> bool:
        return self.closed_at is not None

    def _on_objects(self, msg: Objects) -> None:
        now = time.time_ns()
        if self.closed or time.monotonic() - self.t0 < self.warmup_s:
            return
        with self._lock:
            self.frames += 1
            self.frame_times.append(time.monotonic())
            if msg.cloud_end_ns:
                self.latency_ms.append((now - msg.cloud_end_ns) / 1e6)
            self._pending.append((msg, now))
            if len(self._pending) > MAX_PENDING:  # no truth is coming (a stack without the simulator)
                self.unscored += len(self._pending) - MAX_PENDING
                del self._pending[:-MAX_PENDING]

    def _truth_at(self, stamps: np.ndarray, truths: dict[int, TruthFrame], t_ns: int) -> dict[int, tuple]:
        """Per plant id: (ray hit in the LiDAR frame, stage, mm per px) at ``t_ns``: the truth message
        of that instant, else the hit linearly interpolated between the two around it (the robot
        moves between them) and the larger of their slopes (inf where a message has none)."""
        i = int(np.searchsorted(stamps, t_ns))
        if i < len(stamps) and int(stamps[i]) == t_ns:  # the usual case: truth on the camera's grid
            t0 = t1 = t_ns
        elif 0 < i < len(stamps):
            t0, t1 = int(stamps[i - 1]), int(stamps[i])
        elif len(stamps) and abs(int(stamps[min(i, len(stamps) - 1)]) - t_ns) < 5_000_000:
            t0 = t1 = int(stamps[min(i, len(stamps) - 1)])
        else:
            return {}
        a = 0.0 if t1 == t0 else (t_ns - t0) / (t1 - t0)
        f0, f1 = truths[t0], truths[t1]
        ids, i0, i1 = np.intersect1d(f0.ids, f1.ids, return_indices=True)  # the plants in both
        hit = (1 - a) * f0.hits[i0] + a * f1.hits[i1]
        slope = np.maximum(f0.slope[i0], f1.slope[i1])
        return {int(pid): (hit[k], float(f0.stage[i0[k]]), float(slope[k])) for k, pid in enumerate(ids)}

    def score(self) -> None:
        """Match what arrived so far (truth may arrive after the objects it belongs to)."""
        with self._lock:
            stamps = np.array(sorted(self.truth_msgs), dtype=np.int64)
            truths = dict(self.truth_msgs)
            newest = int(stamps[-1]) if len(stamps) else 0
            ready = [(m, t) for m, t in self._pending if m.header.stamp_ns <= newest]
            self._pending = [(m, t) for m, t in self._pending if m.header.stamp_ns > newest]
        for msg, _ in ready:
            self._score_rays(msg)
            truth = self._truth_at(stamps, truths, msg.header.stamp_ns)
            ids = list(truth)
            hits = np.array([truth[i][0] for i in ids]).reshape(-1, 3)
            for obj in msg.objects:
                self.n_objects += 1
                if obj.status != "ok" or obj.position_lidar is None:
                    self.n_no_range += 1
                    continue
                if not ids:
                    self.unmatched += 1
                    continue
                pos = np.array(obj.position_lidar)
                d = np.linalg.norm(hits - pos, axis=1)
                j = int(np.argmin(d))
                if d[j] > self.gate_m:
                    self.unmatched += 1
                    continue
                sc = self.plants[ids[j]]
                sc.truth.append(hits[j])
                sc.measured.append(pos)
                sc.slope.append(truth[ids[j]][2])
                sc.sigma.append(np.inf if obj.sigma_m is None else obj.sigma_m * 1000.0)
                sc.stage = truth[ids[j]][1]

    def _score_rays(self, msg: Objects) -> None:
        """With the scene at hand, one cast of every object's box-centre ray: a located object's error
        against where that ray meets the scene (fusion alone), and for one without a range whether
        the ray leaves the Mid-40's circular field of view."""
        from services.lidar.virtual import FOV_DEG

        if self.sim is None or not msg.objects:
            return
        t = float(self.sim.scene_time(msg.header.stamp_ns))
        boxes = np.array([o.box for o in msg.objects], dtype=float)
        pts, plant = self.sim.pixel_hits(t, np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], 1),
                                         self.K)
        hit_l = self.sim.kin.lidar_pose(t).to_sensor(pts)  # where the LiDAR would have to look
        ok = np.array([o.status == "ok" and o.position_lidar is not None for o in msg.objects])
        on_plant = ok & (plant >= 0)
        if on_plant.any():
            pos = np.array([o.position_lidar for o, m in zip(msg.objects, on_plant) if m])
            err = (pos - hit_l[on_plant]) * 1000.0
            self.fusion_err_mm.extend(err[np.linalg.norm(err, axis=1) < 1000.0 * self.gate_m])
        h = hit_l[~ok]
        off_axis = np.degrees(np.arccos(np.clip(h[:, 0] / np.linalg.norm(h, axis=1), -1.0, 1.0)))
        self.n_no_range_outside_fov += int(np.count_nonzero(~(off_axis <= FOV_DEG / 2)))  # NaN: nothing hit

    def rate_hz(self) -> float:
        """Frames with objects per second of the measured window (warm-up end to close(), or now):
        a stack that stalls shows it, as it would not in the spacing of the frames that came."""
        start = self.t0 + self.warmup_s
        end = self.closed_at if self.closed_at is not None else time.monotonic()
        with self._lock:
            return self.frames / (end - start) if end > start else 0.0
