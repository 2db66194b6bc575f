"""The paper's ranging bench: cabbage targets at 20 known LiDAR-frame coordinates.

The rig stands still with the LiDAR level, ``lidar_height_m`` above flat soil; each target is set up
on its own (as on a real bench, one at a time) with its centre at the table's coordinate. The truth
for a target is where the camera ray through the centre of its true image box first meets the
target's surface: the point a perfect detector plus a perfect range would give. The fusion service's
accuracy bench compares its estimate against that point.

    bench = RangingBench.from_csv("../shared/reference/fusion_20_targets.csv")
    for i, tgt in enumerate(bench.targets):
        truth = bench.truth(i)                 # TargetTruth: box, centre pixel, point (LiDAR/camera)
        frame = bench.frame(i)                 # the camera image of that setup
        xyz, refl = bench.cloud(i, 0.1)        # 0.1 s of Mid-40 points, LiDAR frame
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.sim.config import FieldConfig, RigConfig, RobotConfig, SimConfig
from services.sim.errors import TargetFileError
from services.sim.geometry import RigKinematics, pixel_rays, rotate
from services.sim.raycast import HeightField, intersect_ellipsoids
from services.sim.render import Frame
from services.sim.scene import KIND_CABBAGE, PART_TARGET, Parts, PlantTruth, _cabbage, assemble_scene
from services.sim.sim import FieldSim, ScenePointSource

DEFAULT_CSV = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "fusion_20_targets.csv"


@dataclass(frozen=True)
class RangingTarget:
    """One row of the target table: id and true centre in the LiDAR frame (metres)."""

    id: int
    centre_lidar: np.ndarray
    paper_measured_lidar: np.ndarray | None = None  # the paper's fused measurement, if the file has it


@dataclass(frozen=True)
class TargetTruth:
    """Truth of one target setup."""

    id: int
    box_xyxy: tuple[float, float, float, float]
    centre_uv: tuple[float, float]  # centre of the true box: where the camera ray is cast
    point_lidar: np.ndarray  # first surface point on that ray, LiDAR frame (m)
    point_cam: np.ndarray  # the same point, camera frame (m)
    range_m: float  # |point_lidar|: what a LiDAR range along the fused direction should read


def load_targets(path: str | Path = DEFAULT_CSV) -> list[RangingTarget]:
    """Read the target table (columns id, true_x_mm, true_y_mm, true_z_mm[, meas_*_mm]).

    Raises `TargetFileError` naming the file and what is wrong with it.
    """
    p = Path(path)
    try:
        rows = list(csv.DictReader(p.read_text().splitlines()))
    except OSError as exc:
        where = ("; the paper's table is not shipped in the repository: it is read from shared/reference/ "
                 "beside the checkout, or give --csv" if p == DEFAULT_CSV else "")
        raise TargetFileError(str(p), f"cannot read ({exc.strerror}){where}") from exc
    need = {"id", "true_x_mm", "true_y_mm", "true_z_mm"}
    if not rows or not need <= set(rows[0]):
        raise TargetFileError(str(p), f"want columns {sorted(need)}, found {sorted(rows[0]) if rows else 'no rows'}")
    out = []
    for k, r in enumerate(rows, start=2):
        try:
            c = np.array([float(r["true_x_mm"]), float(r["true_y_mm"]), float(r["true_z_mm"])]) / 1000
            meas = None
            if {"meas_x_mm", "meas_y_mm", "meas_z_mm"} <= set(r):
                meas = np.array([float(r["meas_x_mm"]), float(r["meas_y_mm"]), float(r["meas_z_mm"])]) / 1000
            out.append(RangingTarget(id=int(r["id"]), centre_lidar=c, paper_measured_lidar=meas))
        except (TypeError, ValueError) as exc:
            raise TargetFileError(str(p), f"line {k}: {exc}") from exc
    return out


def bench_config(seed: int = 0, lidar_height_m: float = 0.6) -> SimConfig:
    """A still, level rig over bare soil: the bench's setting."""
    return SimConfig(
        seed=seed,
        field=FieldConfig(rows=1, length_m=4.0, weeds_per_m2=0.0, clods_per_m2=0.0, stage=0.6),
        rig=RigConfig(height_m=lidar_height_m, pitch_deg=0.0),
        robot=RobotConfig(speed_mps=0.0, start_x_m=0.5),
    )


class RangingBench:
    """Target setups of the ranging bench; each is a small `FieldSim` of its own (built lazily)."""

    def __init__(self, targets: list[RangingTarget], config: SimConfig | None = None, shape: str = "head",
                 head_radius_m: float = 0.06) -> None:
        if shape not in ("head", "plant"):
            raise ValueError(f"shape {shape!r}: want 'head' or 'plant'")
        self.targets = targets
        self.config = config or bench_config()
        self.shape = shape
        self.head_radius_m = head_radius_m
        self._sims: dict[int, FieldSim] = {}
        self._truth: dict[int, TargetTruth] = {}

    @classmethod
    def from_csv(cls, path: str | Path = DEFAULT_CSV, **kw) -> RangingBench:
        return cls(load_targets(path), **kw)

    def sim(self, i: int) -> FieldSim:
        """The scene of target ``i`` (index into `targets`)."""
        if i not in self._sims:
            self._sims[i] = self._build(i)
        return self._sims[i]

    def _build(self, i: int) -> FieldSim:
        cfg = self.config
        tgt = self.targets[i]
        kin = RigKinematics(cfg.rig, cfg.robot, cfg.field.length_m)
        centre_w = kin.lidar_pose(0.0).to_world(tgt.centre_lidar)
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 101, tgt.id]))
        parts = Parts()
        r = self.head_radius_m
        if self.shape == "head":
            A = np.diag([r, r, 0.9 * r])
            parts.add(centre_w[None], A[None], 0, PART_TARGET, np.array([140, 196, 172], np.float32), 0.55, 0.95)
        else:
            c = _cabbage(rng, centre_w - np.array([0, 0, 0.012 + 0.88 * r]), 0.62)
            lc, lA, lalb, lao = c["leaf"]
            parts.add(lc, lA, 0, PART_TARGET, lalb, 0.50, lao)
            if "head" in c:
                hc, hA, halb = c["head"]
                parts.add(hc[None], hA[None], 0, PART_TARGET, halb, 0.55, 0.95)
        truth = PlantTruth(id=tgt.id, name=f"target{tgt.id:02d}", row=0, stage=0.62, stage_name="heading",
                           base=centre_w, head_centre=centre_w, top=centre_w + [0, 0, 0.9 * r], has_head=True,
                           radius_m=r)
        hf = _flat(cfg)
        # A target is a cabbage as far as the boxes go (they are drawn for cabbage owners).
        scene = assemble_scene(cfg, hf, parts, [KIND_CABBAGE], [0], [truth], np.random.default_rng(cfg.seed))
        return FieldSim(cfg, scene=scene)

    def frame(self, i: int) -> Frame:
        """The camera image of target ``i``'s setup (robot still, t = 0)."""
        return self.sim(i).render(0.0)

    def truth(self, i: int) -> TargetTruth:
        """Box, box centre and the surface point the camera ray through that centre meets."""
        if i in self._truth:
            return self._truth[i]
        sim = self.sim(i)
        f = sim.render(0.0)
        if not f.boxes:
            raise ValueError(f"target {self.targets[i].id} is outside the camera's view")
        b = f.boxes[0]
        u, v = (b.xyxy[0] + b.xyxy[2]) / 2, (b.xyxy[1] + b.xyxy[3]) / 2
        K = sim.renderer.K
        ray_c = pixel_rays(np.array(u), np.array(v), K).reshape(1, 3)
        pose = sim.kin.camera_pose(0.0)
        d = rotate(ray_c, pose.R)
        t, hit = intersect_ellipsoids(sim.scene.ell, pose.origin, d)
        if hit[0] < 0:
            raise ValueError(f"target {self.targets[i].id}: the box-centre ray misses the target")
        p_world = pose.origin + t[0] * d[0]
        p_l = sim.kin.lidar_pose(0.0).to_sensor(p_world)
        out = TargetTruth(id=self.targets[i].id, box_xyxy=b.xyxy, centre_uv=(u, v), point_lidar=p_l,
                          point_cam=sim.extrinsic.apply(p_l), range_m=float(np.linalg.norm(p_l)))
        self._truth[i] = out
        return out

    def cloud(self, i: int, duration_s: float = 0.1, range_sigma_m: float = 0.02, t0_s: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
        """``duration_s`` of Mid-40 points (100,000/s, rosette) on target ``i``'s setup, LiDAR frame.

        Returns (xyz (N, 3) metres, reflectivity (N,) uint8) of the rays that returned.
        """
        from services.lidar.virtual import rosette_directions

        sim = self.sim(i)
        n = round(duration_s * 100_000)
        t = t0_s + np.arange(n) * 1e-5
        dirs = rosette_directions(t)
        src = ScenePointSource(sim, range_sigma_m=range_sigma_m, seed=self.config.seed + 1000 * self.targets[i].id)
        r, refl = src.cast(dirs, (t * 1e9).astype(np.int64) + sim.start_ns)
        ok = np.isfinite(r)
        return dirs[ok] * r[ok, None], refl[ok]


def _flat(cfg: SimConfig) -> HeightField:
    x0, x1, y0, y1 = -1.0, cfg.field.length_m + 1.0, -2.0, 2.0
    res = cfg.field.height_field_mm / 1000
    nx, ny = math.ceil((x1 - x0) / res) + 1, math.ceil((y1 - y0) / res) + 1
    return HeightField(z=np.zeros((ny, nx), np.float32), x0=x0, y0=y0, res=res)
