"""Camera intrinsics from chessboard views (Zhang's method, plumb_bob distortion).

Every view goes through :func:`detect_view`: chessboard corners, sub-pixel refinement, then three
checks that each reject the view with a reason a person can act on: the board was not found, corners
lie too near the image border (their refinement window would be cut off), or the board is blurred
(OpenCV's chessboard sharpness: the mean width of a black-to-white transition in pixels).
:func:`calibrate` runs ``cv2.calibrateCamera`` on the accepted views and reports the overall and
per-view RMS reprojection error; :meth:`IntrinsicResult.camera_info` gives the ROS camera_info that
:func:`services.fusion.calib_io.write_camera_info` writes.

:class:`CoverageSelector` decides, for a live stream, whether a view adds coverage (position, size
and tilt of the board in the image) or repeats one already kept.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.calib.errors import CalibInputError, NoUsableViews
from services.fusion.calib_io import CameraInfo

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")

# Defaults for the rejection checks. A sharp board measures 2-3.5 px per edge transition (OpenCV's
# left*.jpg samples: 2.5-3.5); a Gaussian blur of sigma 1.7 px already makes it 5 px.
MAX_EDGE_WIDTH_PX = 5.0
MIN_VIEWS = 3


@dataclass(frozen=True)
class Board:
    """A chessboard target: ``cols`` x ``rows`` inner corners, ``square_m`` metres per square."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2 or self.square_m <= 0 or not math.isfinite(self.square_m):
            raise CalibInputError("board", f"{self.cols}x{self.rows} with {self.square_m} m squares is not a board")
        if self.cols == self.rows:
            # A square pattern has no defined orientation: corner order may flip between views.
            raise CalibInputError("board", f"{self.cols}x{self.rows}: a square corner grid is ambiguous")

    @classmethod
    def parse(cls, text: str, square_m: float) -> Board:
        """``"8x6"`` (inner corners, columns x rows) and a square size in metres."""
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
        if not m:
            raise CalibInputError("--board", f"{text!r} is not COLSxROWS, e.g. 8x6")
        return cls(int(m.group(1)), int(m.group(2)), float(square_m))

    @property
    def pattern(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """(cols*rows, 3) float32 corner positions on the board plane (z = 0), OpenCV's order."""
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2).astype(np.float32)
        return np.hstack([grid * np.float32(self.square_m), np.zeros((len(grid), 1), np.float32)])


@dataclass
class ViewReport:
    """What happened to one view: accepted with its corners, or rejected with a reason."""

    name: str
    accepted: bool
    reason: str | None = None
    corners: np.ndarray | None = None  # (N, 2) float32 pixels, sub-pixel refined
    image_size: tuple[int, int] | None = None  # (width, height)
    edge_width_px: float | None = None
    rms_px: float | None = None  # filled in by calibrate()


def _refine_window(corners: np.ndarray, board: Board) -> int:
    """Half-size of the cornerSubPix window: half the smallest corner spacing (rounded up), 2..11 px.

    A window wider than the spacing would take in the neighbouring corners' edges and bias the fit
    (ROS camera_calibration's rule); 11 is the cap OpenCV's calibration sample uses. The result is
    sensitive to it: on OpenCV's left*.jpg, half-size 9 gives fx 533.2 and 11 gives 536.1 (the
    published 535.9 was made with 11), so we keep the published procedure.
    """
    grid = corners.reshape(board.rows, board.cols, 2)
    d = min(float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
            float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()))
    return int(np.clip(math.ceil(0.5 * d), 2, 11))


def to_gray(image: np.ndarray) -> np.ndarray:
    """An 8-bit single-channel view of a grey or BGR image."""
    import cv2

    if image.dtype != np.uint8:
        raise CalibInputError("image", f"dtype {image.dtype}, expected uint8")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    raise CalibInputError("image", f"shape {image.shape} is neither HxW nor HxWx3")


def detect_view(image: np.ndarray, board: Board, name: str = "view", *, border_px: float | None = None,
                max_edge_width_px: float = MAX_EDGE_WIDTH_PX) -> ViewReport:
    """Find and refine the chessboard corners of one image, or say why the view is rejected.

    ``border_px``: the smallest distance a corner may have from the image edge (default: the
    refinement window's half-size plus 2 px, where cornerSubPix still sees a whole window).
    """
    import cv2

    gray = to_gray(image)
    h, w = gray.shape
    size = (w, h)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, board.pattern, flags=flags)
    if not found or corners is None:
        return ViewReport(name, False, f"board not found ({board.cols}x{board.rows} inner corners)",
                          image_size=size)
    half = _refine_window(corners.reshape(-1, 2), board)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
    corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria).reshape(-1, 2)
    margin = float(half + 2) if border_px is None else float(border_px)
    nearest = float(np.min(np.concatenate([corners[:, 0], corners[:, 1], w - 1 - corners[:, 0],
                                           h - 1 - corners[:, 1]])))
    if nearest < margin:
        return ViewReport(name, False, f"corners near the border ({nearest:.1f} px from the edge, "
                          f"need >= {margin:.1f})", corners, size)
    sharp = cv2.estimateChessboardSharpness(gray, board.pattern, corners.reshape(-1, 1, 2))
    edge_width = float(sharp[0][0])
    if not math.isfinite(edge_width) or edge_width > max_edge_width_px:
        return ViewReport(name, False, f"blurred (edge width {edge_width:.2f} px, limit {max_edge_width_px:.2f})",
                          corners, size, edge_width)
    return ViewReport(name, True, None, corners.astype(np.float32), size, edge_width)


def list_images(folder: str | Path, pattern: str = "*") -> list[Path]:
    """Image files of a folder whose names match ``pattern`` (a glob), sorted by name.

    Raises CalibInputError if the folder is not there, or for a pattern that is empty or reaches
    outside it (absolute, or with a ``..`` part).
    """
    if not pattern or Path(pattern).is_absolute() or ".." in Path(pattern).parts:
        raise CalibInputError("--glob", f"{pattern!r}: give a file name pattern inside the folder, such as '*.png'")
    p = Path(folder)
    if not p.exists():
        raise CalibInputError(str(p), "no such folder")
    if not p.is_dir():
        raise CalibInputError(str(p), "is not a folder")
    return sorted(f for f in p.glob(pattern) if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)


def detect_folder(folder: str | Path, board: Board, pattern: str = "*", **kw) -> list[ViewReport]:
    """:func:`detect_view` on every image of a folder; unreadable files become rejected views."""
    import cv2

    reports = []
    for path in list_images(folder, pattern):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            reports.append(ViewReport(path.name, False, "not a readable image"))
            continue
        reports.append(detect_view(img, board, path.name, **kw))
    return reports


@dataclass
class IntrinsicResult:
    """Result of :func:`calibrate`: K, plumb_bob D, RMS errors and the fate of every view."""

    K: np.ndarray
    D: np.ndarray  # k1, k2, p1, p2, k3
    image_size: tuple[int, int]
    rms_px: float
    views: list[ViewReport]
    board: Board
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)

    @property
    def accepted(self) -> list[ViewReport]:
        return [v for v in self.views if v.accepted]

    @property
    def rejected(self) -> dict[str, str]:
        return {v.name: v.reason or "" for v in self.views if not v.accepted}

    def camera_info(self, camera_name: str = "camera") -> CameraInfo:
        """ROS camera_info of this result (R = I, P = [K | 0], as for a monocular camera)."""
        return CameraInfo(self.image_size[0], self.image_size[1], self.K, self.D, "plumb_bob",
                          camera_name=camera_name)

    def summary(self) -> str:
        """Readable lines: overall result, then each view with its RMS or its rejection reason."""
        k = self.K
        lines = [f"{len(self.accepted)} of {len(self.views)} views used, RMS {self.rms_px:.4f} px",
                 f"fx {k[0, 0]:.3f}  fy {k[1, 1]:.3f}  cx {k[0, 2]:.3f}  cy {k[1, 2]:.3f}",
                 "D (k1 k2 p1 p2 k3) " + " ".join(f"{d:.6f}" for d in self.D)]
        for v in self.views:
            lines.append(f"  {v.name}: " + (f"RMS {v.rms_px:.4f} px" if v.accepted else f"rejected, {v.reason}"))
        return "\n".join(lines)


def calibrate(views: Iterable[ViewReport], board: Board, *, source: str = "views",
              min_views: int = MIN_VIEWS) -> IntrinsicResult:
    """Zhang calibration (``cv2.calibrateCamera``, plumb_bob with k3) over the accepted views.

    Views whose image size differs from the first accepted one are rejected. Raises
    :class:`NoUsableViews` (naming ``source`` and every rejection) when fewer than ``min_views``
    remain.
    """
    import cv2

    views = list(views)
    used: list[ViewReport] = []
    size: tuple[int, int] | None = None
    for v in views:
        if not v.accepted:
            continue
        if size is None:
            size = v.image_size
        elif v.image_size != size:
            v.accepted, v.reason = False, f"image size {v.image_size} differs from {size}"
            continue
        used.append(v)
    if len(used) < min_views or size is None:
        rejected = {v.name: v.reason or "" for v in views if not v.accepted}
        why = "no images" if not views else f"{len(used)} usable view(s), need >= {min_views}"
        if rejected:
            counts: dict[str, int] = {}
            for r in rejected.values():
                key = r.split(" (")[0]
                counts[key] = counts.get(key, 0) + 1
            why += "; rejected: " + ", ".join(f"{n} {k}" for k, n in counts.items())
        raise NoUsableViews(source, why, rejected)
    obj = board.object_points()
    obj_pts = [obj] * len(used)
    img_pts = [v.corners.reshape(-1, 1, 2).astype(np.float32) for v in used]
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-9)
    rms, K, D, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, size, None, None, flags=0,
                                                  criteria=criteria)
    for v, rv, tv in zip(used, rvecs, tvecs):
        proj, _ = cv2.projectPoints(obj, rv, tv, K, D)
        v.rms_px = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - v.corners) ** 2, axis=1))))
    return IntrinsicResult(K, D.reshape(-1)[:5].copy(), size, float(rms), views, board, list(rvecs), list(tvecs))


def calibrate_folder(folder: str | Path, board: Board, **kw) -> IntrinsicResult:
    """Detect every image of ``folder`` and calibrate; see :func:`detect_view` for the options."""
    min_views = kw.pop("min_views", MIN_VIEWS)
    return calibrate(detect_folder(folder, board, **kw), board, source=str(folder), min_views=min_views)


# --------------------------------------------------------------------------------------- coverage
def view_params(corners: np.ndarray, board: Board, image_size: tuple[int, int]) -> np.ndarray:
    """Where and how the board sits in the image: (x, y, size, skew), each roughly in [0, 1].

    x, y: board centre over the image width and height; size: sqrt of the board's outer-quad area
    over the image area; skew: how far the angle at the first corner is from 90 degrees (1 = 45).
    """
    w, h = image_size
    grid = corners.reshape(board.rows, board.cols, 2)
    quad = np.array([grid[0, 0], grid[0, -1], grid[-1, -1], grid[-1, 0]], dtype=np.float64)
    x, y = quad[:, 0], quad[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    a, b = quad[1] - quad[0], quad[3] - quad[0]
    angle = math.acos(float(np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1)))
    skew = min(1.0, abs(math.pi / 2 - angle) / (math.pi / 4))
    c = corners.mean(axis=0)
    return np.array([c[0] / w, c[1] / h, math.sqrt(area / (w * h)), skew])


class CoverageSelector:
    """Keeps a live view only when it differs enough from every view kept so far.

    Distance between two views is the L1 distance of their :func:`view_params`; ``min_distance``
    0.2 means, e.g., the board moved by a fifth of the image, or grew or tilted noticeably.
    """

    def __init__(self, board: Board, min_distance: float = 0.2):
        self.board = board
        self.min_distance = float(min_distance)
        self.params: list[np.ndarray] = []
        self.kept: list[ViewReport] = []
        self.skipped = 0

    def offer(self, view: ViewReport) -> bool:
        """Keep ``view`` if it is accepted and adds coverage; returns whether it was kept."""
        if not view.accepted or view.corners is None or view.image_size is None:
            return False
        p = view_params(view.corners, self.board, view.image_size)
        if self.params and min(float(np.abs(p - q).sum()) for q in self.params) < self.min_distance:
            self.skipped += 1
            return False
        self.params.append(p)
        self.kept.append(view)
        return True

    def coverage(self) -> dict[str, float]:
        """Span of each parameter over the kept views (1 = the whole range seen)."""
        if not self.params:
            return {"x": 0.0, "y": 0.0, "size": 0.0, "skew": 0.0}
        arr = np.array(self.params)
        span = arr.max(axis=0) - arr.min(axis=0)
        return {k: float(min(1.0, s)) for k, s in zip(("x", "y", "size", "skew"), span)}
