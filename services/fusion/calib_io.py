"""Calibration files: ROS ``camera_info`` YAML for intrinsics, a small YAML for the extrinsic.

The camera_info reader and writer follow ROS ``camera_calibration_parsers`` (parse_yml): the same
keys in the same order, each matrix as a block map ``{rows, cols, data}`` with ``data`` as a flow
sequence, ``camera_name`` defaulting to ``unknown`` and ``distortion_model`` to ``plumb_bob`` when
absent on read. Files written here load unchanged in ROS tools and the other way round.

The extrinsic file holds ``T_cam_lidar`` (``p_cam = R @ p_lidar + t``, metres)::

    parent_frame: camera        # optional, informative
    child_frame: lidar          # optional, informative
    rotation: {rows: 3, cols: 3, data: [...]}   # or a nested 3x3 list
    translation: [tx, ty, tz]

or a single 4x4 homogeneous ``matrix`` (``{rows: 4, cols: 4, data: [...]}`` or nested list).
Pure: no sockets, no bus. Used by the fusion service and the calibration tools.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

__all__ = [
    "CalibrationError",
    "CameraInfo",
    "Extrinsic",
    "camera_info_from_yaml",
    "camera_info_to_yaml",
    "extrinsic_from_yaml",
    "extrinsic_to_yaml",
    "read_camera_info",
    "read_extrinsic",
    "write_camera_info",
    "write_extrinsic",
    "write_text",
]

# Tolerance for "is this matrix a rotation": calibration tools write 6+ significant digits,
# so orthonormality holds to ~1e-6; anything worse than 1e-4 is a wrong or scaled matrix.
ROTATION_TOL = 1e-4

# distortion models ROS defines (sensor_msgs/distortion_models.h) and their coefficient counts
_DISTORTION_COUNTS = {"plumb_bob": (5,), "rational_polynomial": (8,), "equidistant": (4,)}


class CalibrationError(ValueError):
    """A calibration file or value is unusable. Carries the source (path or name) and the reason."""

    def __init__(self, source: str, reason: str):
        self.source = str(source)
        self.reason = reason
        super().__init__(f"{self.source}: {reason}")


@dataclass(frozen=True)
class CameraInfo:
    """Camera intrinsics as ROS ``sensor_msgs/CameraInfo`` holds them (row-major arrays)."""

    width: int
    height: int
    K: np.ndarray  # (3, 3) camera matrix
    D: np.ndarray  # (n,) distortion coefficients, model given by distortion_model
    distortion_model: str = "plumb_bob"
    R: np.ndarray = field(default_factory=lambda: np.eye(3))  # (3, 3) rectification
    P: np.ndarray | None = None  # (3, 4) projection; defaults to [K | 0]
    camera_name: str = "camera"

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", np.asarray(self.D, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        P = np.hstack([K, np.zeros((3, 1))]) if self.P is None else self.P
        object.__setattr__(self, "P", np.asarray(P, dtype=np.float64).reshape(3, 4))
        validate_camera_info(self, self.camera_name)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def plumb_bob(self) -> np.ndarray:
        """The five plumb_bob coefficients (k1, k2, p1, p2, k3); zeros padded for shorter D."""
        if self.distortion_model not in ("plumb_bob", "rational_polynomial"):
            raise CalibrationError(
                self.camera_name, f"distortion model {self.distortion_model!r} is not plumb_bob"
            )
        if self.distortion_model == "rational_polynomial" and np.any(self.D[5:8]):
            raise CalibrationError(self.camera_name, "rational_polynomial with k4..k6 is not supported")
        d = np.zeros(5)
        d[: min(5, self.D.size)] = self.D[:5]
        return d


@dataclass(frozen=True)
class Extrinsic:
    """Rigid transform ``T_cam_lidar``: ``p_cam = R @ p_lidar + t`` (metres)."""

    R: np.ndarray
    t: np.ndarray
    parent_frame: str = "camera"
    child_frame: str = "lidar"
    # whether the file named its parent frame (an unlabelled one reads as camera -> lidar)
    parent_given: bool = field(default=True, compare=False)

    def __post_init__(self):
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64)
        if R.shape != (3, 3) or t.shape not in ((3,), (3, 1)):
            raise CalibrationError("extrinsic", f"rotation shape {R.shape}, translation {t.shape}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t.reshape(3))
        validate_rotation(R, "extrinsic")
        if not np.all(np.isfinite(self.t)):
            raise CalibrationError("extrinsic", f"translation is not finite: {self.t.tolist()}")

    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous ``T_cam_lidar``."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def camera_centre_lidar(self) -> np.ndarray:
        """The camera's optical centre in the LiDAR frame, ``-R^T t``."""
        return -self.R.T @ self.t

    def inverse(self) -> Extrinsic:
        """``T_lidar_cam``."""
        return Extrinsic(self.R.T, -self.R.T @ self.t, self.child_frame, self.parent_frame)


def validate_rotation(R: np.ndarray, source: str) -> None:
    """Raise CalibrationError unless R is a proper rotation (orthonormal, det +1, finite)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise CalibrationError(source, f"rotation must be a finite 3x3 matrix, got {R.tolist()}")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOL:
        raise CalibrationError(source, f"rotation is not orthonormal (max |R^T R - I| = {err:.3g})")
    det = float(np.linalg.det(R))
    if det < 0:
        raise CalibrationError(source, f"rotation is a reflection (det = {det:.6f})")


def validate_camera_info(ci: CameraInfo, source: str) -> None:
    """Raise CalibrationError for intrinsics that cannot project: sizes, focal lengths, NaN."""
    if ci.width <= 0 or ci.height <= 0:
        raise CalibrationError(source, f"image size {ci.width}x{ci.height} is not positive")
    for name, arr in (("camera_matrix", ci.K), ("distortion_coefficients", ci.D),
                      ("rectification_matrix", ci.R), ("projection_matrix", ci.P)):
        if not np.all(np.isfinite(arr)):
            raise CalibrationError(source, f"{name} has non-finite values")
    if ci.K[0, 0] <= 0 or ci.K[1, 1] <= 0:
        raise CalibrationError(source, f"focal lengths must be positive, got fx={ci.K[0, 0]} fy={ci.K[1, 1]}")
    if ci.K[2, 2] != 1.0 or ci.K[1, 0] != 0.0 or ci.K[2, 0] != 0.0 or ci.K[2, 1] != 0.0:
        raise CalibrationError(source, f"camera_matrix is not upper-triangular with K[2,2] = 1: {ci.K.tolist()}")
    counts = _DISTORTION_COUNTS.get(ci.distortion_model)
    if counts is None:
        raise CalibrationError(source, f"distortion_model {ci.distortion_model!r} is none of ROS's "
                                       f"({', '.join(_DISTORTION_COUNTS)})")
    # ROS lets plumb_bob carry 4 or 5 numbers, and tools write an empty D for "no distortion"
    if ci.D.size not in (0, *counts) and not (
        ci.distortion_model == "plumb_bob" and ci.D.size in (4, 5)
    ):
        raise CalibrationError(
            source, f"{ci.distortion_model} wants {counts[0]} coefficients, got {ci.D.size}"
        )


# --- camera_info YAML --------------------------------------------------------------------------


def _ros_number(x: float) -> str:
    """Format a double the way yaml-cpp does: shortest round-trip text, integers without '.0'."""
    x = float(x)
    if x == 0.0:
        return "0"
    if x.is_integer() and abs(x) < 1e16:
        return str(int(x))
    return repr(x)


def _yaml_scalar(text: str) -> str:
    """A string as a plain YAML scalar when it reads back unchanged, else double-quoted."""
    try:
        if yaml.safe_load(text) == text and text.strip() == text and "\n" not in text:
            return text
    except yaml.YAMLError:
        pass
    return json.dumps(text)


def _matrix_block(rows: int, cols: int, data: np.ndarray) -> str:
    vals = ", ".join(_ros_number(v) for v in np.asarray(data, dtype=np.float64).reshape(-1))
    return f"\n  rows: {rows}\n  cols: {cols}\n  data: [{vals}]"


def camera_info_to_yaml(ci: CameraInfo) -> str:
    """camera_info YAML text in ROS's key order and layout."""
    name = ci.camera_name if ci.camera_name else "unknown"
    return (
        f"image_width: {int(ci.width)}\n"
        f"image_height: {int(ci.height)}\n"
        f"camera_name: {_yaml_scalar(name)}\n"
        f"camera_matrix:{_matrix_block(3, 3, ci.K)}\n"
        f"distortion_model: {ci.distortion_model}\n"
        f"distortion_coefficients:{_matrix_block(1, ci.D.size, ci.D)}\n"
        f"rectification_matrix:{_matrix_block(3, 3, ci.R)}\n"
        f"projection_matrix:{_matrix_block(3, 4, ci.P)}\n"
    )


def _read_matrix(doc: dict, key: str, shape: tuple[int, int] | None, source: str) -> np.ndarray:
    if key not in doc:
        raise CalibrationError(source, f"missing key {key!r}")
    node = doc[key]
    if not isinstance(node, dict) or not {"rows", "cols", "data"} <= node.keys():
        raise CalibrationError(source, f"{key} must be a map with rows, cols and data")
    try:
        rows, cols = int(node["rows"]), int(node["cols"])
        data = np.asarray(node["data"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError) as exc:
        raise CalibrationError(source, f"{key}: {exc}") from exc
    if rows < 0 or cols < 0:
        raise CalibrationError(source, f"{key} is {rows}x{cols}: rows and cols must be >= 0")
    if shape is not None and (rows, cols) != shape:
        raise CalibrationError(source, f"{key} is {rows}x{cols}, expected {shape[0]}x{shape[1]}")
    if data.size != rows * cols:
        raise CalibrationError(source, f"{key} has {data.size} values for {rows}x{cols}")
    return data.reshape(rows, cols)


def _load_yaml(text: str, source: str) -> dict:
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationError(source, f"not valid YAML: {exc}") from exc
    if not isinstance(doc, dict):
        raise CalibrationError(source, "top level is not a mapping")
    return doc


def camera_info_from_yaml(text: str, source: str = "<camera_info>") -> CameraInfo:
    """Parse camera_info YAML text as ROS does; raise CalibrationError naming the source on error."""
    doc = _load_yaml(text, source)
    for key in ("image_width", "image_height"):
        if key not in doc:
            raise CalibrationError(source, f"missing key {key!r}")
    size = []
    for key in ("image_width", "image_height"):
        v = doc[key]
        if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v != int(v)
                or v < 1):
            # 160.9 was taken as 160: a size is a whole number of pixels, as ROS's parser has it
            raise CalibrationError(source, f"{key}: {v!r} is not a whole number of pixels above 0")
        size.append(int(v))
    width, height = size
    K = _read_matrix(doc, "camera_matrix", (3, 3), source)
    R = _read_matrix(doc, "rectification_matrix", (3, 3), source)
    P = _read_matrix(doc, "projection_matrix", (3, 4), source)
    D = _read_matrix(doc, "distortion_coefficients", None, source).reshape(-1)
    model = str(doc.get("distortion_model", "plumb_bob"))
    name = doc.get("camera_name")
    try:
        return CameraInfo(width, height, K, D, model, R, P, "unknown" if name is None else str(name))
    except CalibrationError as exc:
        raise CalibrationError(source, exc.reason) from exc


def _read_text(path: str | Path) -> str:
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise CalibrationError(str(path), f"cannot read: {exc.strerror or exc}") from exc


def read_camera_info(path: str | Path) -> CameraInfo:
    """Read a ROS camera_info YAML file."""
    return camera_info_from_yaml(_read_text(path), str(path))


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path``, parent folders created; a path that cannot be written (a folder,
    no permission, a full disk) is a :class:`CalibrationError` naming it."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as exc:
        raise CalibrationError(str(path), f"cannot write: {exc.strerror or exc}") from exc


def write_camera_info(path: str | Path, ci: CameraInfo) -> None:
    """Write a ROS camera_info YAML file (parent folders created)."""
    write_text(path, camera_info_to_yaml(ci))


# --- extrinsic YAML ----------------------------------------------------------------------------


def _as_matrix(node, shape: tuple[int, int], key: str, source: str) -> np.ndarray:
    if isinstance(node, dict):
        return _read_matrix({key: node}, key, shape, source)
    try:
        arr = np.asarray(node, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(source, f"{key}: {exc}") from exc
    if arr.size != shape[0] * shape[1]:
        raise CalibrationError(source, f"{key} has {arr.size} values, expected {shape[0]}x{shape[1]}")
    return arr.reshape(shape)


def extrinsic_from_yaml(text: str, source: str = "<extrinsic>") -> Extrinsic:
    """Parse the extrinsic YAML (rotation + translation, or a 4x4 matrix); errors name the source."""
    doc = _load_yaml(text, source)
    if "matrix" in doc:
        T = _as_matrix(doc["matrix"], (4, 4), "matrix", source)
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise CalibrationError(source, f"matrix last row must be [0, 0, 0, 1], got {T[3].tolist()}")
        R, t = T[:3, :3], T[:3, 3]
    elif "rotation" in doc and "translation" in doc:
        R = _as_matrix(doc["rotation"], (3, 3), "rotation", source)
        t = _as_matrix(doc["translation"], (3, 1), "translation", source).reshape(3)
    else:
        raise CalibrationError(source, "needs 'rotation' and 'translation', or 'matrix'")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise CalibrationError(source, "extrinsic has non-finite values")
    try:
        validate_rotation(R, source)
    except CalibrationError as exc:
        raise CalibrationError(source, f"extrinsic {exc.reason}") from exc
    return Extrinsic(R, t, str(doc.get("parent_frame", "camera")), str(doc.get("child_frame", "lidar")),
                     parent_given="parent_frame" in doc)


def extrinsic_to_yaml(ext: Extrinsic) -> str:
    """The extrinsic as YAML text (rotation block + translation), readable by extrinsic_from_yaml."""
    tr = ", ".join(_ros_number(v) for v in ext.t)
    return (
        "# T_cam_lidar: p_cam = R @ p_lidar + t (metres)\n"
        f"parent_frame: {_yaml_scalar(ext.parent_frame)}\n"
        f"child_frame: {_yaml_scalar(ext.child_frame)}\n"
        f"rotation:{_matrix_block(3, 3, ext.R)}\n"
        f"translation: [{tr}]\n"
    )


def read_extrinsic(path: str | Path) -> Extrinsic:
    """Read the extrinsic YAML file."""
    return extrinsic_from_yaml(_read_text(path), str(path))


def write_extrinsic(path: str | Path, ext: Extrinsic) -> None:
    """Write the extrinsic YAML file (parent folders created)."""
    write_text(path, extrinsic_to_yaml(ext))


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix from roll/pitch/yaw in radians (extrinsic X, then Y, then Z)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch),
                              math.sin(pitch), math.cos(yaw), math.sin(yaw))
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


# The fixed rotation between the Livox frame (x forward, y left, z up) and the optical camera
# frame (x right, y down, z forward): p_cam = LIDAR_TO_OPTICAL @ p_lidar for co-located sensors.
LIDAR_TO_OPTICAL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


MAX_MOUNT_OFFSET_M = 5.0  # an extrinsic translation longer than this is in the wrong unit


def check_camera_lidar(extrinsic: Extrinsic, path: str | Path) -> Extrinsic:
    """``extrinsic`` (read from ``path``) as fusion uses it, T_camera_lidar in metres; else
    CalibrationError naming the file: an inverted one (what ``Extrinsic.inverse()`` writes puts every
    point behind the camera) or one in millimetres (a translation longer than any mount)."""
    if extrinsic.parent_given and (extrinsic.parent_frame, extrinsic.child_frame) == ("lidar", "camera"):
        raise CalibrationError(str(path), "it says T_lidar_camera (parent_frame lidar, child_frame camera); "
                                          "fusion wants T_camera_lidar: invert it")
    if float(np.linalg.norm(extrinsic.t)) > MAX_MOUNT_OFFSET_M:
        raise CalibrationError(str(path), f"translation {extrinsic.t.tolist()} is {np.linalg.norm(extrinsic.t):.1f} "
                               f"m long: it is in metres (a camera and LiDAR on one robot are under "
                               f"{MAX_MOUNT_OFFSET_M:g} m apart)")
    return extrinsic
