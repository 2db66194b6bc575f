"""Targetless camera-LiDAR extrinsic calibration: 3D edges of a dense cloud aligned to image edges.

The idea of livox_camera_calib (Yuan et al., 2021), written anew for our stack:

1. **3D edges** of a still scene's accumulated cloud (:func:`cloud_edges`):
   *depth discontinuities* (:func:`depth_edges`): the cloud is binned by direction from the sensor
   into a small-angle range image; a cell whose median range is clearly nearer than a neighbour's
   is on an occluding contour, and its foreground point nearest that neighbour (looking into the
   neighbour too, where the contour may run) is an edge point. *Plane intersections*
   (:func:`plane_edges`): planes fitted per voxel by RANSAC; where two planes of a voxel meet at a
   real angle, points are sampled along their intersection line, inside both planes' support.
2. **Image edges** (:func:`image_edges`): Canny on the smoothed grey image, short fragments
   (texture) removed, then the distance transform: every pixel knows how far the nearest edge is.
3. **Optimisation** (:func:`calibrate_extrinsic`): the extrinsic is perturbed in the camera frame,
   ``p_cam = Exp(w) (R0 p + t0) + dt``. A coarse grid over ``w`` (translation fixed) finds the
   region; a walk along the valley where a translation error mimics a rotation (the two differ only
   through the spread of depths) finds the basin; Levenberg-Marquardt then refines all six
   parameters on truncated edge distances, the truncation shrinking from tens of pixels to two, so
   wrong edges stop pulling once the right ones match.

Reported: the residual (mean distance of inlier edge points to the nearest image edge, px), the
inlier fraction, the contrast of the minimum against the coarse grid, their product as the
confidence (0..1), and the formal 1-sigma uncertainty of rotation and translation from the
Gauss-Newton covariance. Pure numpy and OpenCV: no bus, no sockets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.calib.errors import EdgeExtractionError, InitialGuessError
from services.fusion.calib_io import CameraInfo, Extrinsic

KIND_DEPTH = 0
KIND_PLANE = 1


# ------------------------------------------------------------------------------------- geometry
def rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrix of the rotation vector ``w`` (radians), or (K, 3) -> (K, 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    single = w.ndim == 1
    w = w.reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    k = w / np.where(th > 1e-15, th, 1.0)[:, None]
    Kx = np.zeros((len(w), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    R = np.eye(3)[None] + s * Kx + (1 - c) * (Kx @ Kx)
    return R[0] if single else R


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (e.g. of ``R_est @ R_true.T``, the error)."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def project_points(p_cam: np.ndarray, camera: CameraInfo) -> np.ndarray:
    """Pixels (..., 2) of camera-frame points (..., 3) through K and plumb_bob distortion.

    Points at or behind the camera (z <= 1 cm) come out as NaN.
    """
    z = p_cam[..., 2]
    ok = z > 0.01
    zs = np.where(ok, z, 1.0)
    x, y = p_cam[..., 0] / zs, p_cam[..., 1] / zs
    d = camera.plumb_bob() if camera.D.size else np.zeros(5)
    if np.any(d != 0):
        k1, k2, p1, p2, k3 = d
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = xd, yd
    K = camera.K
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    return np.where(ok[..., None], np.stack([u, v], axis=-1), np.nan)


# ------------------------------------------------------------------------------------- 3D edges
@dataclass
class EdgeCloud:
    """3D edge points of a cloud (LiDAR frame) and which detector found each."""

    points: np.ndarray  # (M, 3) float64
    kind: np.ndarray  # (M,) uint8, KIND_DEPTH or KIND_PLANE
    res_deg: float = 0.0  # angular cell size the depth edges were found at

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def counts(self) -> dict[str, int]:
        return {"depth": int((self.kind == KIND_DEPTH).sum()), "plane": int((self.kind == KIND_PLANE).sum())}


def clean_cloud(xyz: np.ndarray, min_range_m: float = 0.1) -> np.ndarray:
    """Finite points farther than ``min_range_m`` (drops Livox no-returns at the origin), float64."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    keep = np.isfinite(xyz).all(axis=1)
    keep &= np.einsum("ij,ij->i", xyz, xyz) > min_range_m * min_range_m
    return xyz[keep]


def auto_resolution_deg(n_points: int, az: np.ndarray, el: np.ndarray, per_cell: float = 5.0) -> float:
    """Cell size (deg) that gives about ``per_cell`` points per cell over the area the cloud covers."""
    coarse = 0.5
    ci = np.floor((el - el.min()) / coarse).astype(np.int64)
    cj = np.floor((az - az.min()) / coarse).astype(np.int64)
    occupied = len(np.unique(ci * (cj.max() + 1) + cj))
    area = occupied * coarse * coarse
    return float(np.clip(math.sqrt(per_cell * area / max(n_points, 1)), 0.02, 1.0))


def depth_edges(xyz: np.ndarray, *, res_deg: float | None = None, min_jump_m: float = 0.08,
                rel_jump: float = 0.04, per_cell: float = 5.0) -> tuple[np.ndarray, float]:
    """Points on occluding contours: (M, 3) and the cell size used (deg).

    The cloud (seen from the LiDAR origin) is binned by azimuth/elevation; each cell's median range
    stands for it. A cell is a foreground edge when one of its 8 neighbours lies farther by more than
    ``max(min_jump_m, rel_jump * range)`` (the threshold rises with range as the noise and the soil's
    range gradient at grazing incidence do). Empty neighbours are not evidence either way. Each
    edge cell gives one point: of its foreground points and those in its farther neighbours within
    the same range band, the one farthest towards those neighbours.
    """
    xyz = clean_cloud(xyz)
    if len(xyz) < 100:
        return np.zeros((0, 3)), 0.0
    r = np.linalg.norm(xyz, axis=1)
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    res = auto_resolution_deg(len(xyz), az, el, per_cell) if res_deg is None else float(res_deg)
    fi = (el - el.min()) / res + 1  # one empty cell of padding all round
    fj = (az - az.min()) / res + 1
    i, j = np.floor(fi).astype(np.int64), np.floor(fj).astype(np.int64)
    H, W = int(i.max()) + 2, int(j.max()) + 2
    cid = i * W + j
    order = np.lexsort((r, cid))
    cs = cid[order]
    starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
    counts = np.diff(np.r_[starts, len(cs)])
    med = order[starts + counts // 2]  # index of each occupied cell's median-range point
    R = np.full(H * W, np.inf)
    R[cs[starts]] = r[med]
    rep = np.full(H * W, -1, dtype=np.int64)
    rep[cs[starts]] = med
    R = R.reshape(H, W)
    thr = np.maximum(min_jump_m, rel_jump * np.where(np.isfinite(R), R, 0.0))
    # Per cell, the summed direction (in cells) towards its farther neighbours: where the contour is.
    toward = np.zeros((H, W, 2))
    core = (slice(1, H - 1), slice(1, W - 1))
    c = R[core]
    flat = np.arange(H * W).reshape(H, W)[core]
    pair_c, pair_n = [], []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            nb = R[1 + di:H - 1 + di, 1 + dj:W - 1 + dj]
            with np.errstate(invalid="ignore"):
                jump = np.isfinite(c) & np.isfinite(nb) & (nb - c > thr[core])
            toward[core][..., 0] += jump * di
            toward[core][..., 1] += jump * dj
            pair_c.append(flat[jump])
            pair_n.append(flat[jump] + di * W + dj)
    edge = np.abs(toward).sum(axis=2) > 0
    if not edge.any():
        return np.zeros((0, 3)), res
    # A cell's median point lies about half a cell inside the contour (1-2 px in a camera). Look
    # instead at the cell's foreground points and at those that spill into its farther neighbours
    # (same range band: the contour often runs through the neighbour), and keep the one farthest
    # towards the farther neighbours.
    Rf, thrf = R.reshape(-1), thr.reshape(-1)
    own = np.flatnonzero(edge.reshape(-1)[cid])
    own_cell = cid[own]
    pc, pn = np.concatenate(pair_c), np.concatenate(pair_n)
    cell_start = np.zeros(H * W, np.int64)
    cell_count = np.zeros(H * W, np.int64)
    cell_start[cs[starts]] = starts
    cell_count[cs[starts]] = counts
    ct = cell_count[pn]
    seg = np.repeat(cell_start[pn] - np.r_[0, np.cumsum(ct)[:-1]], ct) + np.arange(int(ct.sum()))
    spill = order[seg]
    spill_cell = np.repeat(pc, ct)
    idx = np.r_[own, spill]
    owner = np.r_[own_cell, spill_cell]
    keep = r[idx] <= Rf[owner] + 0.5 * thrf[owner]
    idx, owner = idx[keep], owner[keep]
    g = toward.reshape(-1, 2)[owner]
    score = (fi[idx] - owner // W) * g[:, 0] + (fj[idx] - owner % W) * g[:, 1]  # position along g
    o = np.lexsort((-score, owner))
    ow = owner[o]
    first = np.r_[True, ow[1:] != ow[:-1]]
    return xyz[idx[o][first]], res


def _fit_plane(pts: np.ndarray) -> tuple[np.ndarray, float]:
    c = pts.mean(axis=0)
    q = pts - c
    _, vec = np.linalg.eigh(q.T @ q)  # smallest eigenvector of the 3x3 scatter: the normal
    n = vec[:, 0]
    return n, float(n @ c)


def plane_edges(xyz: np.ndarray, *, voxel_m: float = 0.5, min_points: int = 60, inlier_m: float = 0.03,
                min_angle_deg: float = 30.0, max_planes: int = 3, step_m: float = 0.01,
                support_m: float = 0.05, max_voxel_points: int = 4000, seed: int = 0) -> np.ndarray:
    """Points sampled along the intersection lines of planes that meet inside a voxel, (M, 3).

    Per voxel, up to ``max_planes`` planes are found by RANSAC (64 hypotheses at once, inliers
    within ``inlier_m``, refitted by SVD). Two planes meeting at ``min_angle_deg`` or more give a
    line; it is kept where both planes have points within ``support_m`` of it, and sampled every
    ``step_m``. The loop runs over voxels, not points; a voxel with more than ``max_voxel_points``
    is subsampled (a plane and its extent need a few thousand points).
    """
    xyz = clean_cloud(xyz)
    if len(xyz) < min_points:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    vox = np.floor(xyz / voxel_m).astype(np.int64)
    vox -= vox.min(axis=0)
    span = vox.max(axis=0) + 1
    key = (vox[:, 0] * span[1] + vox[:, 1]) * span[2] + vox[:, 2]
    order = np.argsort(key)
    ks = key[order]
    bounds = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1], True])
    cnt = np.diff(bounds)
    cos_max = math.cos(math.radians(min_angle_deg))
    out: list[np.ndarray] = []
    for v in np.flatnonzero(cnt >= min_points):
        pts = xyz[order[bounds[v]:bounds[v + 1]]]
        if len(pts) > max_voxel_points:  # a plane and its extent need a few thousand points, not all
            pts = pts[rng.choice(len(pts), max_voxel_points, replace=False)]
        planes: list[tuple[np.ndarray, float, np.ndarray]] = []
        rest = pts
        for _ in range(max_planes):
            if len(rest) < min_points:
                break
            tri = rest[rng.integers(0, len(rest), size=(64, 3))]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            norm = np.linalg.norm(n, axis=1)
            good = norm > 1e-9
            if not good.any():
                break
            n = n[good] / norm[good, None]
            dists = np.abs(rest @ n.T - np.einsum("ij,ij->i", n, tri[good, 0])[None, :])
            best = int(np.argmax((dists < inlier_m).sum(axis=0)))
            inl = dists[:, best] < inlier_m
            if inl.sum() < max(min_points // 2, 0.15 * len(pts)):
                break
            nrm, off = _fit_plane(rest[inl])
            inl = np.abs(rest @ nrm - off) < inlier_m
            planes.append((nrm, off, rest[inl]))
            rest = rest[~inl]
        for a in range(len(planes)):
            for b in range(a + 1, len(planes)):
                n1, c1, p1 = planes[a]
                n2, c2, p2 = planes[b]
                if abs(float(n1 @ n2)) > cos_max:
                    continue
                d = np.cross(n1, n2)
                d /= np.linalg.norm(d)
                centre = np.vstack([p1, p2]).mean(axis=0)
                A = np.vstack([n1, n2, d])
                p0 = np.linalg.solve(A, np.array([c1, c2, float(d @ centre)]))
                spans = []
                for p in (p1, p2):
                    rel = p - p0
                    s = rel @ d
                    off_line = np.linalg.norm(rel - s[:, None] * d, axis=1)
                    near = s[off_line < support_m]
                    if len(near) < 5:
                        break
                    spans.append((np.percentile(near, 2), np.percentile(near, 98)))
                if len(spans) < 2:
                    continue
                lo, hi = max(spans[0][0], spans[1][0]), min(spans[0][1], spans[1][1])
                if hi - lo < 4 * step_m:
                    continue
                s = np.arange(lo, hi, step_m)
                out.append(p0 + s[:, None] * d)
    return np.vstack(out) if out else np.zeros((0, 3))


def cloud_edges(xyz: np.ndarray, *, planes: bool = True, **kw) -> EdgeCloud:
    """Depth-discontinuity and (optionally) plane-intersection edges of a cloud."""
    dkw = {k: kw[k] for k in ("res_deg", "min_jump_m", "rel_jump", "per_cell") if k in kw}
    dep, res = depth_edges(xyz, **dkw)
    pl = plane_edges(xyz, **{k: kw[k] for k in ("voxel_m", "min_points", "inlier_m", "min_angle_deg")
                             if k in kw}) if planes else np.zeros((0, 3))
    pts = np.vstack([dep, pl])
    kind = np.r_[np.full(len(dep), KIND_DEPTH, np.uint8), np.full(len(pl), KIND_PLANE, np.uint8)]
    return EdgeCloud(pts, kind, res)


# ---------------------------------------------------------------------------------- image edges
def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    H, W = img.shape
    u = np.clip(u, 0, W - 1.001)
    v = np.clip(v, 0, H - 1.001)
    x0, y0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fx, fy = u - x0, v - y0
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


@dataclass
class ImageEdges:
    """Edge pixels of an image, their sub-pixel positions and normals, and for every pixel the
    distance to (and index of) the nearest edge pixel."""

    mask: np.ndarray  # (H, W) bool
    dist: np.ndarray  # (H, W) float32, px to the nearest edge pixel
    nearest: np.ndarray | None = None  # (H, W) int32 index into edge_xy of the nearest edge pixel
    edge_xy: np.ndarray | None = None  # (E, 2) float64 sub-pixel edge positions (x, y)
    edge_n: np.ndarray | None = None  # (E, 2) float64 unit normals (gradient direction)

    @property
    def shape(self) -> tuple[int, int]:
        return self.mask.shape

    def _inside(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        H, W = self.dist.shape
        u, v = uv[..., 0], uv[..., 1]
        inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u <= W - 1.001) & (v <= H - 1.001)
        return inside, np.where(inside, u, 0.0), np.where(inside, v, 0.0)

    def sample(self, uv: np.ndarray, cap: float) -> np.ndarray:
        """Bilinear distance at pixels ``uv`` (..., 2), capped at ``cap``; off-image or NaN gives ``cap``."""
        import cv2

        shape = uv.shape[:-1]
        flat = uv.reshape(-1, 2).astype(np.float32)
        flat[~np.isfinite(flat).all(axis=1)] = -10.0  # outside: remap's border value
        # cv2.remap wants maps of at most 32767 columns: lay the points out as rows of 4096.
        n = len(flat)
        cols = 4096
        rows = -(-n // cols) if n else 0
        pad = np.full((rows * cols, 2), -10.0, np.float32)
        pad[:n] = flat
        m = pad.reshape(rows, cols, 2)
        val = cv2.remap(self.dist, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=float(cap)) if n else np.zeros((0, cols), np.float32)
        return np.minimum(val.reshape(-1)[:n].astype(np.float64), cap).reshape(shape)

    def sample_maps(self, u: np.ndarray, v: np.ndarray, cap: float) -> np.ndarray:
        """Capped bilinear distance at float32 pixel maps ``u``, ``v`` of shape (K, M), M < 32767."""
        import cv2

        val = cv2.remap(self.dist, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(cap))
        return np.minimum(val, np.float32(cap))

    def point_to_line(self, uv: np.ndarray, cap: float) -> np.ndarray:
        """Signed distance of pixels ``uv`` (N, 2) to the local line of their nearest edge.

        The line passes through the nearest edge pixel's sub-pixel position along its normal; the
        result is smooth in ``uv`` (what Gauss-Newton wants) where the integer distance map is not.
        Points farther than ``cap`` from any edge, or off the image, give ``cap`` (no pull).
        """
        inside, us, vs = self._inside(uv)
        H, W = self.dist.shape
        k = self.nearest[np.clip(np.rint(vs).astype(np.int64), 0, H - 1), np.clip(np.rint(us).astype(np.int64), 0, W - 1)]
        q, n = self.edge_xy[k], self.edge_n[k]
        du, dv = us - q[:, 0], vs - q[:, 1]
        r = du * n[:, 0] + dv * n[:, 1]
        far = ~inside | (du * du + dv * dv > cap * cap)
        return np.where(far, cap, np.clip(r, -cap, cap))


def image_edges(image: np.ndarray, *, sigma: float = 1.0, low_pct: float = 80.0, high_pct: float = 95.0,
                min_length_px: int = 40) -> ImageEdges:
    """Edges of a grey or BGR image, short fragments dropped, plus their distance map.

    Colour counts as much as brightness: a dark green leaf on dark soil differs in hue, not in grey.
    Each CIE Lab channel's Sobel gradient is scaled by its own 99th percentile and, per pixel, the
    strongest channel's gradient goes into Canny's hysteresis (thresholds at the ``low_pct`` and
    ``high_pct`` percentiles of that magnitude, so they follow the image's contrast). Fragments
    (8-connected) under ``min_length_px`` pixels are texture, not structure, and are removed.
    """
    import cv2

    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise EdgeExtractionError("image", f"{image.dtype} {image.shape}, expected uint8 HxW or HxWx3")
    g = cv2.GaussianBlur(image, (0, 0), sigma) if sigma > 0 else image
    chans = cv2.cvtColor(g, cv2.COLOR_BGR2LAB) if g.ndim == 3 else g[..., None]
    gxs, gys, mags = [], [], []
    for c in range(chans.shape[2]):
        ch = np.ascontiguousarray(chans[..., c]).astype(np.float32)
        gx = cv2.Sobel(ch, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(ch, cv2.CV_32F, 0, 1, ksize=3)
        m = np.hypot(gx, gy)
        # A clean synthetic image is flat almost everywhere: its 99th percentile may be 0, so fall
        # back to the pixels that have a gradient at all; a channel with none is left out.
        p99 = float(np.percentile(m, 99))
        if p99 <= 1e-6:
            live = m[m > 1e-3 * float(m.max())]
            p99 = float(np.percentile(live, 99)) if live.size else 0.0
        scale = 1.0 / p99 if p99 > 0 else 0.0
        gxs.append(gx * scale)
        gys.append(gy * scale)
        mags.append(m * scale)
    k = np.argmax(np.stack(mags), axis=0)[None]
    gx = np.take_along_axis(np.stack(gxs), k, 0)[0]
    gy = np.take_along_axis(np.stack(gys), k, 0)[0]
    mag = np.take_along_axis(np.stack(mags), k, 0)[0]
    if float(mag.max()) <= 1e-6:
        raise EdgeExtractionError("image", "no gradients (a featureless or empty image)")
    lo, hi = (float(v) for v in np.percentile(mag, [low_pct, high_pct]))
    if hi <= 1e-6:  # mostly flat: thresholds from the pixels that have a gradient
        lo, hi = (float(v) for v in np.percentile(mag[mag > 1e-3 * float(mag.max())], [low_pct, high_pct]))
    # A clean image's edges all have the same strength; the top percentile then equals it and
    # nothing would pass. Half the strongest gradient always lets the strongest edges through.
    hi = min(hi, 0.5 * float(mag.max()))
    lo = min(lo, 0.8 * hi)
    s = 1000.0 / hi  # Canny takes int16 derivatives: keep three significant digits
    edges = cv2.Canny(np.round(gx * s).astype(np.int16), np.round(gy * s).astype(np.int16), lo * s, hi * s,
                      L2gradient=True) > 0
    if min_length_px > 1 and edges.any():
        _, labels, stats, _ = cv2.connectedComponentsWithStats(edges.astype(np.uint8), connectivity=8)
        keep = stats[:, cv2.CC_STAT_AREA] >= min_length_px
        keep[0] = False
        edges = keep[labels]
    if not edges.any():
        raise EdgeExtractionError("image", "no edges found (a featureless or empty image)")
    dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # Nearest edge pixel of every pixel: OpenCV labels zero pixels 1.. in raster order.
    _, labels = cv2.distanceTransformWithLabels((~edges).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    ey, ex = np.nonzero(edges)
    nx, ny = gx[ey, ex], gy[ey, ex]
    norm = np.hypot(nx, ny)
    norm = np.where(norm > 0, norm, 1.0)
    nx, ny = nx / norm, ny / norm
    # Sub-pixel edge position: the peak of a parabola through the gradient magnitude across the edge.
    m0 = mag[ey, ex]
    mm = _bilinear(mag, ex - nx, ey - ny)
    mp = _bilinear(mag, ex + nx, ey + ny)
    den = mm - 2 * m0 + mp
    off = np.clip(np.where(den < -1e-9, 0.5 * (mm - mp) / np.where(den < -1e-9, den, -1.0), 0.0), -0.5, 0.5)
    edge_xy = np.stack([ex + off * nx, ey + off * ny], axis=1).astype(np.float64)
    return ImageEdges(edges, dist.astype(np.float32), (labels - 1).astype(np.int32), edge_xy,
                      np.stack([nx, ny], axis=1).astype(np.float64))


# --------------------------------------------------------------------------------- optimisation
@dataclass
class ExtrinsicResult:
    """Outcome of :func:`calibrate_extrinsic`."""

    extrinsic: Extrinsic
    initial: Extrinsic
    residual_px: float  # mean distance of inlier edge points to the nearest image edge
    rms_px: float  # RMS of the same
    inlier_fraction: float  # share of in-view edge points within inlier_px of an image edge
    contrast: float  # 1 - cost(solution) / median cost over the coarse grid
    confidence: float  # inlier_fraction * contrast, 0..1
    sigma_rot_deg: np.ndarray  # formal 1-sigma of the rotation about camera x, y, z
    sigma_t_m: np.ndarray  # formal 1-sigma of the translation along camera x, y, z
    n_edges: int  # 3D edge points in view at the start
    coarse_rotation_deg: float  # size of the rotation the coarse search applied
    spread_rot_deg: float = 0.0  # largest rotation between the result and any restart within
    spread_t_m: float = 0.0  # spread_share of its inlier share (and the same for translation)
    stages: list[dict] = field(default_factory=list)
    outside_search: str = ""  # why the result lies beyond the searched range (confidence then 0)

    def summary(self) -> str:
        """A readable account of the result."""
        e = self.extrinsic
        rot = rotation_angle_deg(e.R @ self.initial.R.T)
        dt = float(np.linalg.norm(e.t - self.initial.t))
        return "\n".join([
            f"edge points in view {self.n_edges}; moved {rot:.3f} deg and {100 * dt:.2f} cm from the initial guess",
            (f"residual {self.residual_px:.3f} px (RMS {self.rms_px:.3f}), inliers {100 * self.inlier_fraction:.1f} %, "
             f"contrast {self.contrast:.3f}, confidence {self.confidence:.3f}"),
            "formal sigma: rotation " + " ".join(f"{s:.4f}" for s in self.sigma_rot_deg) + " deg, translation "
            + " ".join(f"{100 * s:.3f}" for s in self.sigma_t_m) + " cm (camera x y z)",
            (f"restarts fitting almost as well lie within {self.spread_rot_deg:.3f} deg and "
             f"{100 * self.spread_t_m:.2f} cm of the result"),
            *([f"not trusted: {self.outside_search}"] if self.outside_search else []),
        ])


def _in_view(uv: np.ndarray, shape: tuple[int, int], margin: float) -> np.ndarray:
    H, W = shape
    return (np.isfinite(uv).all(axis=1) & (uv[:, 0] >= -margin) & (uv[:, 0] <= W - 1 + margin)
            & (uv[:, 1] >= -margin) & (uv[:, 1] <= H - 1 + margin))


def _levenberg_marquardt(resid, n: int, step: float, max_iter: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimise ``|resid(x)|^2`` from x = 0 with a fixed forward-difference step (in parameter units).

    A fixed step matters here: the residuals come from images sampled on a pixel grid, so the step
    should stay a fraction of a pixel whatever the size of x. Returns (x, residuals, Jacobian).
    """
    x = np.zeros(n)
    r = resid(x)
    cost = float(r @ r)
    lam = 1e-3
    eye = np.eye(n)
    J = np.zeros((len(r), n))
    for _ in range(max_iter):
        for j in range(n):
            J[:, j] = (resid(x + step * eye[j]) - r) / step
        A, g = J.T @ J, J.T @ r
        diag = np.diag(np.diag(A)) + 1e-9 * eye
        improved = False
        for _ in range(8):
            try:
                dx = -np.linalg.solve(A + lam * diag, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            r_new = resid(x + dx)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                x, r = x + dx, r_new
                rel = (cost - c_new) / max(cost, 1e-12)
                cost = c_new
                lam = max(lam / 3, 1e-7)
                improved = True
                break
            lam *= 4
        if not improved or float(np.abs(dx).max()) < 1e-3 or rel < 1e-7:
            break
    return x, r, J


def _grid_costs(Rs: np.ndarray, ts: np.ndarray | None, pts: np.ndarray, camera: CameraInfo, img: ImageEdges,
                cap: float, chunk: int = 64) -> np.ndarray:
    """Mean capped edge distance of ``pts`` (camera frame) moved by each candidate ``(R_k, t_k)``.

    One matrix product per chunk of candidates, projected in float32 and sampled straight from the
    resulting (candidates x points) pixel maps: this is the hot loop of the grid searches.
    """
    K = camera.K.astype(np.float32)
    d = camera.plumb_bob() if camera.D.size else np.zeros(5)
    distorted = bool(np.any(d != 0))
    P0 = np.ascontiguousarray(pts.T, dtype=np.float32)  # (3, M)
    out = np.empty(len(Rs))
    for a in range(0, len(Rs), chunk):
        R = Rs[a:a + chunk].astype(np.float32)
        n = len(R)
        P = (R.reshape(n * 3, 3) @ P0).reshape(n, 3, -1)
        if ts is not None:
            P += ts[a:a + chunk, :, None].astype(np.float32)
        z = P[:, 2]
        front = z > 0.01
        zi = np.where(front, 1.0 / np.where(front, z, 1.0), 0.0).astype(np.float32)
        x, y = P[:, 0] * zi, P[:, 1] * zi
        if distorted:
            k1, k2, p1, p2, k3 = (np.float32(c) for c in d)
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
        u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
        v = K[1, 1] * y + K[1, 2]
        u[~front] = -10.0  # off the image: remap's border value, the cap
        out[a:a + n] = img.sample_maps(u, v, cap).mean(axis=1)
    return out


def calibrate_extrinsic(edges: EdgeCloud, img: ImageEdges, camera: CameraInfo, init: Extrinsic, *,
                        coarse_range_deg: float = 5.0, n_starts: int = 8,
                        trans_range_m: float = 0.08, trans_step_m: float = 0.02, n_refine: int = 4,
                        valley_rounds: int = 2, coarse_step_deg: float = 1.0,
                        valley_tau_px: float = 20.0, candidate_taus_px: tuple[float, ...] = (20.0, 10.0, 5.0),
                        final_taus_px: tuple[float, ...] = (10.0, 5.0, 3.0, 2.0), line_below_px: float = 3.0,
                        final_restart_m: float = 0.01, spread_share: float = 0.002,
                        inlier_px: float = 3.0,
                        max_points: int = 20000, min_points: int = 100, seed: int = 0,
                        source: str = "initial guess") -> ExtrinsicResult:
    """Refine ``init`` (``T_cam_lidar``) so that projected 3D edges fall on image edges.

    Stages: a rotation grid (``coarse_range_deg`` in ``coarse_step_deg`` steps about each camera
    axis); from its ``n_starts`` best distinct rotations, a walk along the rotation-translation
    valley (translations within ``trans_range_m``); the ``n_refine`` best candidates refined in 6-DoF
    on ``candidate_taus_px`` and ranked by inlier share; the winner refined on every edge point over
    ``final_taus_px``, then restarted ``final_restart_m`` either way along each valley axis, keeping
    the solution with the most inliers; restarts within ``spread_share`` of its inlier share give
    the reported spread. Distances are truncated at each stage's tau; tau <= ``line_below_px`` uses the
    point-to-line distance. Inliers are points within ``inlier_px`` of an image edge.

    Raises :class:`InitialGuessError` when fewer than ``min_points`` edge points project into the
    image under ``init`` (a singular or wildly wrong guess, or the wrong image), and
    :class:`EdgeExtractionError` when the cloud has too few edges.
    """
    if len(edges) < min_points:
        raise EdgeExtractionError("cloud", f"{len(edges)} 3D edge points, need >= {min_points}")
    if (camera.width, camera.height) != (img.shape[1], img.shape[0]):
        raise EdgeExtractionError("image", f"image is {img.shape[1]}x{img.shape[0]}, camera_info says "
                                           f"{camera.width}x{camera.height}")
    R0, t0 = init.R, init.t
    pc0 = edges.points @ R0.T + t0
    margin = math.tan(math.radians(coarse_range_deg)) * camera.fx  # what the search may bring in
    vis = _in_view(project_points(pc0, camera), img.shape, margin)
    n_vis = int(vis.sum())
    if n_vis < min_points:
        raise InitialGuessError(source, f"only {n_vis} of {len(edges)} edge points project into the image "
                                        f"(need >= {min_points}): the guess looks away from the scene")
    pc0 = pc0[vis]
    rng = np.random.default_rng(seed)
    if len(pc0) > max_points:
        pc0 = pc0[rng.choice(len(pc0), max_points, replace=False)]
    f = 0.5 * (camera.fx + camera.fy)
    z_med = float(np.median(pc0[:, 2]))
    # Parameters in "pixels": 1 unit of rotation turns the view by ~1 px, 1 unit of translation
    # moves a point at the median depth by ~1 px. That makes one finite-difference step fit all six.
    rot_unit, t_unit = 1.0 / f, z_med / f

    def transform(x: np.ndarray, pts: np.ndarray) -> np.ndarray:
        Rw = rotvec_to_matrix(x[:3] * rot_unit)
        return pts @ Rw.T + x[3:] * t_unit

    # 1) coarse rotation grid, translation held at the guess
    steps = np.arange(-coarse_range_deg, coarse_range_deg + 1e-9, coarse_step_deg)
    grid = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    sub = pc0 if len(pc0) <= 3000 else pc0[rng.choice(len(pc0), 3000, replace=False)]
    tau_c = 1.5 * math.radians(coarse_step_deg) * f
    costs = _grid_costs(rotvec_to_matrix(np.radians(grid)), None, sub, camera, img, tau_c)
    best = int(np.argmin(costs))
    stages = [{"stage": "coarse", "candidates": len(grid), "best_deg": grid[best].tolist(),
               "cost_px": float(costs[best]), "median_cost_px": float(np.median(costs))}]

    def refine(x: np.ndarray, tau: float, pts: np.ndarray, max_iter: int = 40):
        # Wide truncations use the distance map (a basin tens of pixels wide); narrow ones the
        # point-to-line distance, which is smooth and sub-pixel.
        line = tau <= line_below_px

        def resid(dx: np.ndarray) -> np.ndarray:
            uv = project_points(transform(x + dx, pts), camera)
            return img.point_to_line(uv, tau) if line else img.sample(uv, tau)

        dx, r, J = _levenberg_marquardt(resid, 6, 0.25 if line else 0.5, max_iter=max_iter)
        return x + dx, (r, J)

    # 2) A translation error looks, at the median depth, like a rotation: the rotation grid lands
    #    somewhere in the valley where the two trade off. Walk the valley: for the best few distinct
    #    rotations, try translations on a grid, each with the rotation that cancels its shift at the
    #    median depth (dt_x -> -dt_x / z about camera y, dt_y -> +dt_y / z about camera x), so only
    #    the depth-dependent part of the translation changes the cost.
    starts = []
    for k in np.argsort(costs):
        if all(np.abs(grid[k] - grid[s]).max() > 1.5 * coarse_step_deg for s in starts):
            starts.append(int(k))
        if len(starts) == n_starts:
            break
    ts = np.arange(-trans_range_m, trans_range_m + 1e-9, trans_step_m)
    tgrid = np.stack(np.meshgrid(ts, ts, ts, indexing="ij"), -1).reshape(-1, 3)
    tau_v = valley_tau_px
    # the valley grid has ~10^4 candidates per start: half the points suffice. Where all of pc0 is
    # kept in sub, these are its first rows in range-image order (the nearer part of the view); a
    # random half measured worse on the simulator's seed 8 (worst of 7 guesses 0.073 against 0.056
    # deg, cabbage bench calib --scene-seed 8, 2026-12-23), so the order is left as it is
    sub_v = sub[:1500]

    def comp(dt: np.ndarray) -> np.ndarray:  # (..., 3) translations -> cancelling rotation vectors
        return np.stack([dt[..., 1] / z_med, -dt[..., 0] / z_med, np.zeros(dt.shape[:-1])], axis=-1)

    def to_x(wv: np.ndarray, dt: np.ndarray) -> np.ndarray:  # valley coordinates -> parameters
        return np.r_[(wv + comp(dt)) / rot_unit, dt / t_unit]

    cands: list[tuple[float, np.ndarray]] = []
    for k in starts:
        # Valley coordinates: wv is the view's shift at the median depth, dt what varies with depth.
        wv, dt = np.radians(grid[k]), np.zeros(3)
        for _ in range(valley_rounds):
            def rot_resid(dw: np.ndarray, wv=wv, dt=dt) -> np.ndarray:
                return img.sample(project_points(transform(to_x(wv + dw * rot_unit, dt), sub), camera), tau_v)

            wv = wv + _levenberg_marquardt(rot_resid, 3, 0.5, max_iter=8)[0] * rot_unit
            tc = dt + tgrid
            Rv = rotvec_to_matrix(wv[None, :] + comp(tc))  # small angles: adding rotation vectors is enough
            vc = _grid_costs(Rv, tc, sub_v, camera, img, tau_v)
            j = int(np.argmin(vc))
            dt = tc[j]
        cands.append((float(vc[j]), to_x(wv, dt)))
    cands.sort(key=lambda c: c[0])
    # 3) refine the best candidates in all six parameters down to a few pixels, on the subsample,
    #    and keep the one that puts most edge points on image edges: the right basin stands out by
    #    its inlier share (85 % against 50 % for a wrong one on the simulator's field).
    best_x, best_score = None, -1.0
    for _, x in cands[:n_refine]:
        for tau in candidate_taus_px:
            x, _ = refine(x, tau, sub, max_iter=30)
        score = float((img.sample(project_points(transform(x, sub), camera), 2 * inlier_px) <= inlier_px).mean())
        stages.append({"stage": "candidate", "x_deg_m": np.r_[np.degrees(x[:3] * rot_unit), x[3:] * t_unit].round(4).tolist(),
                       "inliers": score})
        if score > best_score:
            best_x, best_score = x, score
    x = best_x
    stages.append({"stage": "valley", "starts": len(starts), "translations": len(tgrid), "inliers": best_score})

    # 4) refinement on all points, the truncation shrinking
    res = None
    for tau in final_taus_px:
        x, res = refine(x, tau, pc0, max_iter=50)
        stages.append({"stage": f"tau {tau:g}px", "cost_px": float(np.mean(np.abs(res[0])))})

    # 5) The valley is shallow near the end too: neighbouring minima a few millimetres apart along
    #    it differ by a fraction of a percent of inliers. Restart the narrow stages from +-1 cm
    #    along each axis of the valley and keep the solution with the most inliers.
    def inliers(xx: np.ndarray) -> float:
        return float((img.sample(project_points(transform(xx, pc0), camera), 2 * inlier_px) <= inlier_px).mean())

    best_share = inliers(x)
    sols = [(best_share, x)]
    wv0 = x[:3] * rot_unit - comp(x[3:] * t_unit)
    for k in range(3 * (final_restart_m > 0)):
        for sign in (-1.0, 1.0):
            dt = x[3:] * t_unit
            dt = dt + sign * final_restart_m * np.eye(3)[k]
            xr = to_x(wv0, dt)
            for tau in final_taus_px[1:]:
                xr, rr = refine(xr, tau, pc0, max_iter=50)
            share = inliers(xr)
            sols.append((share, xr))
            if share > best_share:
                x, res, best_share = xr, rr, share
    # How far apart the solutions are that fit (almost) as well as the best: an honest measure of
    # how flat the valley is here, where the formal sigma assumes independent edge errors.
    near = [xs for share, xs in sols if share >= best_share - spread_share]
    Rx = rotvec_to_matrix(x[:3] * rot_unit)
    spread_rot = max(rotation_angle_deg(rotvec_to_matrix(xs[:3] * rot_unit) @ Rx.T) for xs in near)
    spread_t = max(float(np.linalg.norm((xs[3:] - x[3:]) * t_unit)) for xs in near)
    stages.append({"stage": "restarts", "inliers": best_share, "near_best": len(near)})

    d = img.sample(project_points(transform(x, pc0), camera), 10 * inlier_px)
    inl = d <= inlier_px
    inlier_fraction = float(inl.mean())
    residual = float(d[inl].mean()) if inl.any() else float("nan")
    rms = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("nan")
    # Contrast: how much better the solution is than a typical coarse candidate, on the coarse scale.
    sol_cost = float(img.sample(project_points(transform(x, sub), camera), tau_c).mean())
    contrast = float(np.clip(1.0 - sol_cost / max(float(np.median(costs)), 1e-9), 0.0, 1.0))
    # Formal covariance from the last Jacobian (in parameter units, then deg and m).
    sig_r = sig_t = np.full(3, np.nan)
    if res is not None:
        r_last, J = res
        used = np.abs(r_last) < final_taus_px[-1]  # capped residuals carry no information
        J = J[used]
        dof = max(int(used.sum()) - 6, 1)
        s2 = float(r_last[used] @ r_last[used]) / dof
        try:
            cov = np.linalg.inv(J.T @ J) * s2
            sd = np.sqrt(np.clip(np.diag(cov), 0, None))
            sig_r, sig_t = np.degrees(sd[:3] * rot_unit), sd[3:] * t_unit
        except np.linalg.LinAlgError:
            pass
    Rw = rotvec_to_matrix(x[:3] * rot_unit)
    R = Rw @ R0
    t = Rw @ t0 + x[3:] * t_unit
    # Re-orthonormalise: the product of two rotations drifts at the 1e-16 level only, but be exact.
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    est = Extrinsic(R, t, init.parent_frame, init.child_frame)
    # A fit that wandered far beyond the searched range is no answer, however well it scores: there
    # every edge point may shrink onto a few pixels of one image edge (100 % inliers, high contrast).
    moved_deg = rotation_angle_deg(R @ R0.T)
    moved_m = float(np.linalg.norm(x[3:] * t_unit))
    outside = ""
    if moved_deg > coarse_range_deg + 2.0 or moved_m > trans_range_m + 0.05:
        outside = (f"it moved {moved_deg:.1f} deg and {100 * moved_m:.1f} cm from the initial guess, beyond the "
                   f"{coarse_range_deg:g} deg and {100 * trans_range_m:g} cm searched")
        stages.append({"stage": "bounds", "moved_deg": moved_deg, "moved_m": moved_m})
    confidence = 0.0 if outside else inlier_fraction * contrast
    return ExtrinsicResult(est, init, residual, rms, inlier_fraction, contrast, confidence,
                           np.asarray(sig_r), np.asarray(sig_t), n_vis,
                           float(np.degrees(np.linalg.norm(np.radians(grid[best])))), spread_rot, spread_t, stages,
                           outside)
