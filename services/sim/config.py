"""Configuration of the virtual field, the robot and the sensor rig.

Everything the simulator draws is a pure function of a `SimConfig` (which carries the seed) and the
scene time, so two processes holding the same config see the same field at the same instant.

Frames (see DESIGN.md):
  * field / world: X along the rows, Y to the left, Z up, metres; the soil surface is near Z = 0.
  * LiDAR: Livox convention, x forward, y left, z up.
  * camera: optical, x right, y down, z forward. ``p_cam = R p_lidar + t`` (``T_cam_lidar``).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.sim.errors import SimConfigError


class _Model(BaseModel):
    # no field of a scene means anything at inf or nan (weeds=inf reached numpy's Poisson draw)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CameraIntrinsics(_Model):
    """Pinhole intrinsics; the default is the paper's 1624 x 1240 px camera with an 8 mm lens."""

    width: int = Field(1624, gt=16)
    height: int = Field(1240, gt=16)
    fx: float = Field(1778.0, gt=0)
    fy: float = Field(1778.0, gt=0)
    cx: float = 811.5
    cy: float = 619.5

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> CameraIntrinsics:
        """Intrinsics of the same camera at ``factor`` times the resolution (for small previews)."""
        return CameraIntrinsics(
            width=max(17, round(self.width * factor)),
            height=max(17, round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
        )


class RigConfig(_Model):
    """Where the sensors sit on the robot and how they look at the row.

    The LiDAR is mounted ``height_m`` above the soil, pitched down by ``pitch_deg`` (so its x axis
    meets the soil 1-2 m ahead, like the paper's rig). The camera sits at ``camera_in_lidar_m``
    (a 5-10 cm baseline) looking the same way as the LiDAR x axis, turned by the small mounting
    error ``camera_rpy_deg`` so the extrinsic is not a pure axis swap.
    """

    height_m: float = Field(0.9, gt=0.05, lt=5.0)
    pitch_deg: float = Field(35.0, ge=-10.0, le=89.0)
    lidar_forward_m: float = 0.0  # LiDAR position ahead of the robot reference point
    lidar_left_m: float = 0.0
    camera_in_lidar_m: tuple[float, float, float] = (0.0, -0.07, -0.025)
    camera_rpy_deg: tuple[float, float, float] = (0.4, -0.6, 0.3)
    intrinsics: CameraIntrinsics = CameraIntrinsics()


class FieldConfig(_Model):
    """The crop: rows, spacing, growth stage, weeds and soil."""

    rows: int = Field(5, ge=1, le=15)
    row_spacing_m: float = Field(0.6, gt=0.1)
    in_row_spacing_m: float = Field(0.45, gt=0.05)
    length_m: float = Field(12.0, gt=2.0, le=200.0)
    # Growth stage of the field, 0 = just transplanted seedling, 1 = harvest-ready head.
    stage: float = Field(0.5, ge=0.0, le=1.0)
    stage_spread: float = Field(0.08, ge=0.0, le=0.5)  # per-plant variation around `stage`
    position_jitter_m: float = Field(0.025, ge=0.0, le=0.5)
    missing_fraction: float = Field(0.04, ge=0.0, lt=1.0)  # gaps where a transplant failed
    weeds_per_m2: float = Field(6.0, ge=0.0, le=200.0)
    seedling_like_weed_fraction: float = Field(0.4, ge=0.0, le=1.0)
    clods_per_m2: float = Field(25.0, ge=0.0, le=400.0)
    soil_wetness: float = Field(0.4, ge=0.0, le=1.0)  # 0 dry and pale, 1 wet and dark
    soil_texture_mm: float = Field(2.5, gt=0.5, le=20.0)  # albedo map resolution
    height_field_mm: float = Field(5.0, gt=1.0, le=50.0)  # geometry grid resolution


class SunConfig(_Model):
    """Sun direction and brightness; ``diffuse`` is the share of light from the sky."""

    elevation_deg: float = Field(45.0, ge=5.0, le=90.0)
    azimuth_deg: float = 140.0  # from +X towards +Y
    brightness: float = Field(1.0, gt=0.05, le=3.0)
    diffuse: float = Field(0.35, ge=0.0, le=1.0)

    def direction(self) -> np.ndarray:
        """Unit vector from the ground towards the sun, world frame."""
        el, az = math.radians(self.elevation_deg), math.radians(self.azimuth_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


class RobotConfig(_Model):
    """The robot drives along the row at ``speed_mps``; at the field's end it starts over."""

    speed_mps: float = Field(0.5, ge=0.0, le=5.0)
    start_x_m: float = 0.5
    lateral_m: float = 0.0  # robot centre line, world Y (0 = over the middle row)
    yaw_deg: float = Field(0.0, ge=-30.0, le=30.0)


class CameraEffects(_Model):
    """Photometric settings of the camera render."""

    exposure_ms: float = Field(4.0, gt=0.0, le=100.0)
    gain: float = Field(1.0, gt=0.05, le=8.0)  # multiplies scene radiance before the tone curve
    gamma: float = Field(1.0 / 2.2, gt=0.1, le=1.5)
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # B, G, R multipliers
    noise_sigma: float = Field(2.5, ge=0.0, le=40.0)  # digital numbers, 8-bit
    defocus_px: float = Field(0.0, ge=0.0, le=8.0)


class SimConfig(_Model):
    """The whole simulation: one seed, one field, one rig, one robot, one sun."""

    seed: int = Field(0, ge=0, lt=2**63)  # numpy's generators take no negative seed
    field: FieldConfig = FieldConfig()
    rig: RigConfig = RigConfig()
    sun: SunConfig = SunConfig()
    robot: RobotConfig = RobotConfig()
    camera: CameraEffects = CameraEffects()

    @model_validator(mode="after")
    def _check(self) -> SimConfig:
        if self.robot.start_x_m >= self.field.length_m - 2.0:
            raise SimConfigError("robot.start_x_m", f"{self.robot.start_x_m} leaves under 2 m of field")
        # OpenCV's remap, which both the soil texture and the height field go through, takes images
        # under 32767 pixels a side.
        f = self.field
        for name, mm in (("soil_texture_mm", f.soil_texture_mm), ("height_field_mm", f.height_field_mm)):
            if (f.length_m + 2.0) / (mm / 1000) >= 32000:
                raise SimConfigError(f"field.{name}", f"{mm} mm over a {f.length_m} m field exceeds 32000 cells; "
                                                      "use a coarser grid or a shorter field")
        return self
