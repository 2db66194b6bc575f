"""Rigid transforms of the rig: world <-> LiDAR <-> camera, and the pinhole projection."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.sim.config import CameraIntrinsics, RigConfig, RobotConfig

# Optical camera axes expressed from LiDAR axes: cam x = -lidar y, cam y = -lidar z, cam z = lidar x.
R_OPTICAL_FROM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for (..., 3) vectors: R applied to each row.

    Written as an einsum on purpose: a BLAS matrix product of (N, 3) by (3, 3) may wake every
    OpenBLAS thread, which on a busy 2-core robot costs 50x the arithmetic.
    """
    return np.einsum("...j,ij->...i", v, R)


def unrotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R`` for (..., 3) vectors: R transposed applied to each row (see `rotate`)."""
    return np.einsum("...j,ji->...i", v, R)


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation from roll/pitch/yaw in radians (applied x, then y, then z)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


@dataclass(frozen=True)
class Extrinsic:
    """``T_cam_lidar``: ``p_cam = R @ p_lidar + t``."""

    R: np.ndarray
    t: np.ndarray

    def apply(self, p_lidar: np.ndarray) -> np.ndarray:
        """Map (..., 3) LiDAR-frame points into the camera frame."""
        return rotate(p_lidar, self.R) + self.t

    def inverse_apply(self, p_cam: np.ndarray) -> np.ndarray:
        """Map (..., 3) camera-frame points into the LiDAR frame."""
        return unrotate(p_cam - self.t, self.R)

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform."""
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m


@dataclass(frozen=True)
class Pose:
    """A sensor pose in the world: ``p_world = R @ p_sensor + origin``."""

    R: np.ndarray
    origin: np.ndarray

    def to_sensor(self, p_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) into this sensor's frame."""
        return unrotate(p_world - self.origin, self.R)

    def to_world(self, p_sensor: np.ndarray) -> np.ndarray:
        """Sensor-frame points (..., 3) into the world."""
        return rotate(p_sensor, self.R) + self.origin


def extrinsic_from_rig(rig: RigConfig) -> Extrinsic:
    """The camera-from-LiDAR extrinsic that the rig config describes."""
    roll, pitch, yaw = (math.radians(a) for a in rig.camera_rpy_deg)
    R = rpy(roll, pitch, yaw) @ R_OPTICAL_FROM_LIDAR
    c = np.asarray(rig.camera_in_lidar_m, dtype=float)
    return Extrinsic(R=R, t=-R @ c)


class RigKinematics:
    """Robot motion along the row and the resulting LiDAR and camera poses at scene time t (s).

    The robot drives at constant speed from ``start_x_m``; when it would run out of field (3 m of
    crop must stay ahead of it to fill the view) it starts over, so a scene runs forever.
    """

    VIEW_AHEAD_M = 3.5

    def __init__(self, rig: RigConfig, robot: RobotConfig, field_length_m: float) -> None:
        self.rig = rig
        self.robot = robot
        self.extrinsic = extrinsic_from_rig(rig)
        self.travel_m = max(field_length_m - robot.start_x_m - self.VIEW_AHEAD_M, 0.5)
        yaw = math.radians(robot.yaw_deg)
        self._R_world_lidar = rot_z(yaw) @ rot_y(math.radians(rig.pitch_deg))
        self._heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        self._mount = rot_z(yaw) @ np.array([rig.lidar_forward_m, rig.lidar_left_m, rig.height_m])
        # World-from-camera rotation: R_wc = R_wl @ R_cl^T.
        self._R_world_cam = self._R_world_lidar @ self.extrinsic.R.T
        self._cam_offset_world = self._R_world_lidar @ np.asarray(rig.camera_in_lidar_m, dtype=float)

    def robot_xy(self, t_s: np.ndarray | float) -> np.ndarray:
        """Robot reference point (world X, Y) at scene time ``t_s``; shape (..., 2)."""
        t = np.asarray(t_s, dtype=float)
        s = np.mod(self.robot.speed_mps * t, self.travel_m)
        x = self.robot.start_x_m + s * self._heading[0]
        y = self.robot.lateral_m + s * self._heading[1]
        return np.stack([x, y], axis=-1)

    def lap(self, t_s: float) -> int:
        """How many times the robot has started over by scene time ``t_s``."""
        return math.floor(self.robot.speed_mps * t_s / self.travel_m)

    def lidar_origin(self, t_s: np.ndarray | float) -> np.ndarray:
        """LiDAR optical centre in the world at ``t_s``; shape (..., 3)."""
        xy = self.robot_xy(t_s)
        return np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))], axis=-1) + self._mount

    def lidar_pose(self, t_s: float) -> Pose:
        """LiDAR pose in the world at scene time ``t_s``."""
        return Pose(R=self._R_world_lidar, origin=self.lidar_origin(t_s))

    def camera_pose(self, t_s: float) -> Pose:
        """Camera pose (optical axes) in the world at scene time ``t_s``."""
        return Pose(R=self._R_world_cam, origin=self.lidar_origin(t_s) + self._cam_offset_world)

    @property
    def R_world_lidar(self) -> np.ndarray:
        return self._R_world_lidar

    def velocity(self) -> np.ndarray:
        """World velocity of the rig (m/s), constant between restarts."""
        return self.robot.speed_mps * self._heading


def project(p_cam: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """Pinhole projection of (..., 3) camera-frame points to (..., 2) pixels (no distortion)."""
    z = p_cam[..., 2]
    return np.stack([K.fx * p_cam[..., 0] / z + K.cx, K.fy * p_cam[..., 1] / z + K.cy], axis=-1)


def pixel_rays(u: np.ndarray, v: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """Unit camera-frame rays through pixel centres (u, v); shape (..., 3)."""
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)
