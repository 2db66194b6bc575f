"""A calibration data set from the field simulator: one still scene seen by both sensors.

The robot stands still; the camera renders one frame and the Mid-40's rosette (the lidar service's
scan pattern) is ray-cast against the same scene for ``seconds`` of sensor time, with the sensor's
2 cm range noise. The simulator's true extrinsic comes along, and an initial guess perturbed by a
given rotation and translation, so the extrinsic calibration can be checked against the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.calib.extrinsics import rotvec_to_matrix
from services.fusion.calib_io import CameraInfo, Extrinsic

MID40_POINTS_PER_S = 100_000


@dataclass
class SimCalibData:
    """Image, accumulated cloud, intrinsics, true extrinsic and a perturbed initial guess."""

    image: np.ndarray  # (H, W, 3) BGR
    xyz: np.ndarray  # (N, 3) float32, LiDAR frame
    camera: CameraInfo
    truth: Extrinsic
    init: Extrinsic


def perturb(ext: Extrinsic, angle_deg: float, offset_m: float, seed: int = 0) -> Extrinsic:
    """``ext`` turned by ``angle_deg`` about a random axis (camera frame) and moved by ``offset_m``
    in a random direction: ``p_cam' = Rd (R p + t) + d``."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    Rd = rotvec_to_matrix(axis * math.radians(angle_deg))
    return Extrinsic(Rd @ ext.R, Rd @ ext.t + offset_m * direction, ext.parent_frame, ext.child_frame)


def make_sim_data(*, seconds: float = 10.0, seed: int = 3, field_length_m: float = 5.0, rows: int = 3,
                  init_angle_deg: float = 3.0, init_offset_m: float = 0.05, init_seed: int = 1,
                  chunk: int = 50_000) -> SimCalibData:
    """Render and ray-cast a small field (``rows`` rows, ``field_length_m`` long) from a still robot."""
    from services.lidar.virtual import rosette_directions
    from services.sim.config import FieldConfig, RobotConfig, SimConfig
    from services.sim.sim import FieldSim, ScenePointSource

    cfg = SimConfig(seed=seed, field=FieldConfig(length_m=field_length_m, rows=rows),
                    robot=RobotConfig(speed_mps=0.0))
    sim = FieldSim(cfg)
    frame = sim.render(0.0, with_truth=False)
    src = ScenePointSource(sim)
    n = round(seconds * MID40_POINTS_PER_S)
    parts = []
    for a in range(0, n, chunk):  # chunks bound the caster's (rays x plants) temporaries
        k = np.arange(a, min(a + chunk, n))
        dirs = rosette_directions(k / MID40_POINTS_PER_S)
        r, _ = src.cast(dirs, np.zeros(len(k), np.int64))  # scene time 0 for every shot: a still scene
        ok = np.isfinite(r)
        parts.append((dirs[ok] * r[ok, None]).astype(np.float32))
    xyz = np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
    K = cfg.rig.intrinsics
    camera = CameraInfo(K.width, K.height, K.matrix(), np.zeros(5), "plumb_bob", camera_name="sim")
    truth = Extrinsic(sim.extrinsic.R, sim.extrinsic.t)
    return SimCalibData(frame.bgr, xyz, camera, truth, perturb(truth, init_angle_deg, init_offset_m, init_seed))


def write_sim_data(data: SimCalibData, out: str | Path) -> dict[str, Path]:
    """Write image.png, cloud.pcd (binary), camera.yaml, truth.yaml and init.yaml into ``out``."""
    import cv2

    from services.calib.pcd import write_pcd
    from services.fusion.calib_io import write_camera_info, write_extrinsic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in ("image.png", "cloud.pcd", "camera.yaml", "truth.yaml", "init.yaml")}
    cv2.imwrite(str(paths["image.png"]), data.image)
    write_pcd(paths["cloud.pcd"], data.xyz)
    write_camera_info(paths["camera.yaml"], data.camera)
    write_extrinsic(paths["truth.yaml"], data.truth)
    write_extrinsic(paths["init.yaml"], data.init)
    return paths
