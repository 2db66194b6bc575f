"""Dense clouds of a still scene for the extrinsic calibration: from files or accumulated frames.

A Mid-40 draws its rosette over the field of view; a still scene needs tens of seconds of frames
(about 100,000 points each second) before depth edges are sharp. :class:`CloudAccumulator` gathers
frames with a bound on memory; :func:`load_cloud` reads a PCD file (our reader), a Livox ``.lvx``
recording (the lidar service's reader and packet decoder) or a ``.npy`` (N, 3) array.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from services.calib.errors import CalibInputError

DEFAULT_MAX_POINTS = 6_000_000  # 70 MB of float32 xyz: a minute of Mid-40 data


class CloudAccumulator:
    """Concatenates point frames (LiDAR frame, metres) up to ``max_points``; counts what it drops.

    No-returns (all-zero points) and non-finite points are dropped on the way in.
    """

    def __init__(self, max_points: int = DEFAULT_MAX_POINTS):
        self.max_points = int(max_points)
        self._parts: list[np.ndarray] = []
        self.n_points = 0
        self.frames = 0
        self.dropped = Counter()

    def add(self, xyz: np.ndarray) -> int:
        """Add one frame's (N, 3) points; returns how many were kept."""
        arr = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
        good = np.isfinite(arr).all(axis=1) & np.any(arr != 0, axis=1)
        self.dropped["invalid"] += int(len(arr) - good.sum())
        arr = arr[good]
        room = self.max_points - self.n_points
        if len(arr) > room:
            self.dropped["over_capacity"] += len(arr) - max(room, 0)
            arr = arr[:max(room, 0)]
        if len(arr):
            self._parts.append(arr)
            self.n_points += len(arr)
        self.frames += 1
        return len(arr)

    @property
    def full(self) -> bool:
        return self.n_points >= self.max_points

    def points(self) -> np.ndarray:
        """All points so far, (N, 3) float32."""
        if not self._parts:
            return np.zeros((0, 3), np.float32)
        if len(self._parts) > 1:
            self._parts = [np.concatenate(self._parts)]
        return self._parts[0]


def read_lvx_points(path: str | Path, max_points: int = DEFAULT_MAX_POINTS) -> tuple[np.ndarray, Counter]:
    """Every valid point of a ``.lvx`` recording, (N, 3) float32, and the count of rejected packets."""
    from services.lidar.lvx import LvxFormatError, LvxReader
    from services.lidar.protocol import CountingDecoder, to_cartesian

    try:
        reader = LvxReader(path)
    except OSError as exc:
        raise CalibInputError(str(path), f"cannot read: {exc.strerror or exc}") from exc
    except LvxFormatError as exc:
        raise CalibInputError(str(path), f"not a usable .lvx file: {exc}") from exc
    dec = CountingDecoder()
    acc = CloudAccumulator(max_points)
    try:
        for _, datagram in reader.packets():
            pkt = dec.decode(datagram)
            if pkt is None:
                continue
            cart = to_cartesian(pkt.points, pkt.data_type)
            acc.add(cart.xyz[cart.valid])
            if acc.full:
                break
    except LvxFormatError as exc:
        if acc.n_points == 0:
            raise CalibInputError(str(path), f"not a usable .lvx file: {exc}") from exc
        dec.errors["truncated_file"] += 1  # keep what was read before the damage
    errors = Counter(dec.errors) + Counter(reader.errors)
    return acc.points(), errors


def load_cloud(path: str | Path, max_points: int = DEFAULT_MAX_POINTS) -> np.ndarray:
    """(N, 3) float32 points from a ``.pcd``, ``.lvx`` or ``.npy`` file; CalibInputError otherwise."""
    from services.calib.pcd import read_pcd

    p = Path(path)
    if not p.exists():
        raise CalibInputError(str(p), "no such file")
    suffix = p.suffix.lower()
    if suffix == ".pcd":
        xyz = read_pcd(p).xyz
    elif suffix == ".lvx":
        xyz, _ = read_lvx_points(p, max_points)
    elif suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise CalibInputError(str(p), f"not a numpy array file: {exc}") from exc
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise CalibInputError(str(p), f"array of shape {arr.shape}, expected (N, 3)")
        if not np.issubdtype(arr.dtype, np.integer) and not np.issubdtype(arr.dtype, np.floating):
            raise CalibInputError(str(p), f"array of {arr.dtype}, expected real numbers (x, y, z in metres)")
        xyz = arr[:, :3].astype(np.float32)
    else:
        raise CalibInputError(str(p), f"unknown cloud format {suffix!r} (use .pcd, .lvx or .npy)")
    acc = CloudAccumulator(max_points)
    acc.add(xyz)
    if acc.n_points == 0:
        raise CalibInputError(str(p), "holds no valid points")
    return acc.points()
