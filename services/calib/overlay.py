"""The visual check: LiDAR points projected over the camera image, coloured by depth.

With a good extrinsic, colour changes follow the outlines in the image (a plant's points stop at
its leaves' edges); a wrong one shows as a halo of near colours on the soil beside each plant.
"""

from __future__ import annotations

import numpy as np

from services.calib.errors import CalibInputError
from services.calib.extrinsics import project_points
from services.fusion.calib_io import CameraInfo, Extrinsic


def in_view(xyz: np.ndarray, camera: CameraInfo, extrinsic: Extrinsic) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixels (u, v, rounded) and camera depths of the LiDAR points (N, 3) that land in the image."""
    pc = np.asarray(xyz, dtype=np.float64).reshape(-1, 3) @ extrinsic.R.T + extrinsic.t
    uv = project_points(pc, camera)
    ok = np.isfinite(uv).all(axis=1)
    u = np.rint(uv[ok, 0]).astype(np.int64)
    v = np.rint(uv[ok, 1]).astype(np.int64)
    z = pc[ok, 2]
    inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    return u[inside], v[inside], z[inside]


def depth_colours(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """BGR uint8 colours (N, 3) for depths: red near, through yellow and green, to blue far."""
    import cv2

    t = np.clip((np.asarray(depth, dtype=np.float64) - near) / max(far - near, 1e-6), 0.0, 1.0)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(256, 3)
    return lut[np.round((1.0 - t) * 255).astype(np.int64)]


def render_overlay(image: np.ndarray, xyz: np.ndarray, camera: CameraInfo, extrinsic: Extrinsic, *,
                   radius: int = 1, max_points: int = 60_000, near: float | None = None,
                   far: float | None = None, alpha: float = 0.8, seed: int = 0) -> np.ndarray:
    """The image (BGR or grey) with the cloud's points drawn over it, coloured by camera depth.

    Far points are drawn first so nearer ones stay on top; ``near``/``far`` default to the 2nd and
    98th depth percentiles of the points in view. A legend with the depth range goes in a corner.
    Raises :class:`CalibInputError` for an image of another size than ``camera``'s (the points
    would land in the wrong places) or a negative ``radius``.
    """
    import cv2

    if radius < 0:
        raise CalibInputError("radius", f"the dot radius is {radius} px; it must be >= 0")
    if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
        raise CalibInputError("image", f"image is {image.shape[1]}x{image.shape[0]}, camera_info says "
                                       f"{camera.width}x{camera.height}: give the camera_info of that size")
    if image.ndim == 2:
        out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    else:
        out = image.copy()
    H, W = out.shape[:2]
    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    u, v, z = in_view(pts, camera, extrinsic)
    if len(z):
        lo = float(np.percentile(z, 2)) if near is None else near
        hi = float(np.percentile(z, 98)) if far is None else far
        order = np.argsort(-z, kind="stable")  # far first: later (nearer) writes win
        u, v, z = u[order], v[order], z[order]
        col = depth_colours(z, lo, hi)
        dots = [(du, dv) for du in range(-radius, radius + 1) for dv in range(-radius, radius + 1)
                if du * du + dv * dv <= radius * radius + radius]
        layer = out.copy()
        for du, dv in dots:  # a handful of offsets; each paints every point at once
            uu, vv = u + du, v + dv
            keep = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
            layer[vv[keep], uu[keep]] = col[keep]
        out = layer if alpha >= 1.0 else cv2.addWeighted(layer, alpha, out, 1.0 - alpha, 0.0)
        text = f"depth {lo:.2f} m (red) .. {hi:.2f} m (blue), {len(z)} points"
        scale = max(0.4, W / 1600.0)
        cv2.putText(out, text, (10, int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(out, text, (10, int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return out
