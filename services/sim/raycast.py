"""Vectorised ray casting against the scene geometry: a ground height field and ellipsoids.

Pure numpy/scipy; no loop over rays. Ellipsoids are grouped by owner (one plant, one weed); a ray is
tested against an owner's ellipsoids only when it crosses the owner's bounding sphere, which keeps
the work near (rays x ellipsoids actually nearby) instead of (rays x every ellipsoid in the field).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from services.sim.errors import RayInputError

NO_HIT = -2
GROUND = -1


@dataclass
class HeightField:
    """Soil height z(x, y) on a regular grid; bilinear between nodes, clamped outside."""

    TILE_M: ClassVar[float] = 0.1
    TILE_REACH: ClassVar[int] = 3

    z: np.ndarray  # (ny, nx) float32, row = y index, column = x index
    x0: float
    y0: float
    res: float

    def __post_init__(self) -> None:
        self.zmin = float(self.z.min())
        self.zmax = float(self.z.max())
        self.z = np.ascontiguousarray(self.z, dtype=np.float32)
        # Local height bounds: max/min per tile, spread over TILE_REACH tiles around it, so a ray
        # segment that stays within that reach of its middle only needs marching between them.
        k = max(1, round(self.TILE_M / self.res))
        ny, nx = self.z.shape
        ty, tx = -(-ny // k), -(-nx // k)
        padded = np.pad(self.z, ((0, ty * k - ny), (0, tx * k - nx)), mode="edge").reshape(ty, k, tx, k)
        ker = np.ones((2 * self.TILE_REACH + 1, 2 * self.TILE_REACH + 1), np.uint8)
        self._tile = k * self.res
        self._tmax = cv2.dilate(padded.max(axis=(1, 3)), ker, borderType=cv2.BORDER_REPLICATE)
        self._tmin = cv2.erode(padded.min(axis=(1, 3)), ker, borderType=cv2.BORDER_REPLICATE)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height at world (x, y); any shape; clamped to the border outside the grid.

        OpenCV's remap does the lookup (about 20x numpy's fancy indexing); it places samples on a
        1/32-cell lattice, 0.16 mm at the default 5 mm grid.
        """
        shape = np.shape(x)
        gx = ((np.ravel(x) - self.x0) / self.res).astype(np.float32)
        gy = ((np.ravel(y) - self.y0) / self.res).astype(np.float32)
        n = gx.size
        cols = min(max(n, 1), 16384)
        rows = -(-n // cols) if n else 1
        pad = rows * cols - n
        if pad:
            gx = np.concatenate([gx, np.zeros(pad, np.float32)])
            gy = np.concatenate([gy, np.zeros(pad, np.float32)])
        h = cv2.remap(self.z, gx.reshape(rows, cols), gy.reshape(rows, cols), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
        return h.ravel()[:n].astype(np.float64).reshape(shape)

    def local_bounds(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Lowest and highest soil within the tile reach of each (x, y), and that reach (m)."""
        ty, tx = self._tmax.shape
        j = np.clip(((np.asarray(x) - self.x0) / self._tile).astype(np.int64), 0, tx - 1)
        i = np.clip(((np.asarray(y) - self.y0) / self._tile).astype(np.int64), 0, ty - 1)
        return self._tmin[i, j].astype(np.float64), self._tmax[i, j].astype(np.float64), self.TILE_REACH * self._tile

    def normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Upward unit normal from central differences; shape (..., 3)."""
        e = self.res
        x, y = np.asarray(x, float), np.asarray(y, float)
        # The four neighbours in one lookup.
        h = self.height(np.stack([x + e, x - e, x, x]), np.stack([y, y, y + e, y - e]))
        dzdx = (h[0] - h[1]) / (2 * e)
        dzdy = (h[2] - h[3]) / (2 * e)
        n = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


@dataclass
class EllipsoidSet:
    """Ellipsoids ``X = centre + A u, |u| = 1``, grouped by owner.

    ``owner_ell`` lists each owner's ellipsoid indices, padded with -1, so the caster can gather an
    owner's parts for every ray that reaches it in one fancy-index.
    """

    centre: np.ndarray  # (M, 3)
    A: np.ndarray  # (M, 3, 3): columns are the scaled semi-axes
    owner: np.ndarray  # (M,) int
    n_owners: int

    def __post_init__(self) -> None:
        m = len(self.centre)
        self.A_inv = np.linalg.inv(self.A) if m else np.zeros((0, 3, 3))
        # The caster gathers these per (ray, part) pair: rows of A^-1 as 9 columns, and A^-1 c.
        self.A_inv_cols = np.ascontiguousarray(self.A_inv.reshape(-1, 9).T)
        self.A_inv_c = np.ascontiguousarray(np.einsum("mij,mj->im", self.A_inv, self.centre))
        # Bounding radius: the largest |A u| over |u| = 1, A's spectral norm. The longest column is
        # that only when the columns are orthogonal (the scene's semi-axes); a sheared or symmetric
        # A reaches further, and a smaller sphere would cull rays that hit.
        self.radius = np.linalg.norm(self.A, ord=2, axis=(1, 2)) if m else np.zeros(0)
        counts = np.bincount(self.owner, minlength=self.n_owners) if m else np.zeros(self.n_owners, int)
        width = int(counts.max()) if self.n_owners and m else 1
        self.owner_ell = np.full((self.n_owners, width), -1, dtype=np.int64)
        order = np.argsort(self.owner, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        slot = np.arange(m) - np.repeat(starts, counts)
        self.owner_ell[self.owner[order], slot] = order
        # Bounding sphere of each owner: centre of its parts' centres, radius covering every part.
        self.owner_centre = np.zeros((self.n_owners, 3))
        self.owner_radius = np.zeros(self.n_owners)
        if m:
            for k in range(3):
                self.owner_centre[:, k] = np.bincount(self.owner, self.centre[:, k], self.n_owners)
            self.owner_centre /= np.maximum(counts, 1)[:, None]
            reach = np.linalg.norm(self.centre - self.owner_centre[self.owner], axis=1) + self.radius
            np.maximum.at(self.owner_radius, self.owner, reach)

    @property
    def top(self) -> np.ndarray:
        """Highest point of each ellipsoid, (M, 3): maximise z = c_z + a3 . u over |u| = 1."""
        a3 = self.A[:, 2, :]
        u = a3 / np.linalg.norm(a3, axis=1, keepdims=True)
        return self.centre + np.einsum("mij,mj->mi", self.A, u)


def check_rays(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate and broadcast ray input; raise `RayInputError` naming what is wrong."""
    d = np.asarray(dirs, dtype=float)
    if d.ndim != 2 or d.shape[1] != 3:
        raise RayInputError("dirs", f"shape {d.shape}, want (N, 3)")
    o = np.broadcast_to(np.asarray(origins, dtype=float), d.shape)
    if not np.isfinite(d).all():
        raise RayInputError("dirs", f"{int((~np.isfinite(d)).any(axis=1).sum())} rays hold NaN or inf")
    if not np.isfinite(o).all():
        raise RayInputError("origins", "NaN or inf")
    n = np.linalg.norm(d, axis=1)
    if len(n) and n.min() < 1e-9:
        raise RayInputError("dirs", f"{int((n < 1e-9).sum())} zero-length directions")
    return o, d / n[:, None]


def intersect_heightfield(
    hf: HeightField, o: np.ndarray, d: np.ndarray, step_m: float = 0.03, max_steps: int = 48, refine: int = 3
) -> np.ndarray:
    """Distance along each unit ray to its first crossing of the soil; NaN where it never meets it.

    The ray is sampled between the heights zmax and zmin of the field (the only span where it can
    cross), then the first sign change is refined by bisection.
    """
    o = np.broadcast_to(o, d.shape)
    n = len(d)
    t = np.full(n, np.nan)
    down = d[:, 2] < -1e-9
    low = o[:, 2] < hf.zmax  # only origins below the highest soil can be under it
    above = np.ones(n, bool)
    if low.any():
        above[low] = o[low, 2] >= hf.height(o[low, 0], o[low, 1])
    idx = np.nonzero(down & above)[0]
    if not len(idx):
        return t
    oo, dd = o[idx], d[idx]
    t0 = np.maximum((oo[:, 2] - hf.zmax) / -dd[:, 2], 0.0)
    t1 = (oo[:, 2] - hf.zmin) / -dd[:, 2]
    # Narrow each segment to the local soil bounds where the whole segment lies within their reach.
    mid = oo + (0.5 * (t0 + t1))[:, None] * dd
    zlo, zhi, reach = hf.local_bounds(mid[:, 0], mid[:, 1])
    half = 0.5 * (t1 - t0) * np.hypot(dd[:, 0], dd[:, 1])
    near = half < reach - hf._tile  # margin: the middle may sit anywhere in its tile
    t0 = np.where(near, np.maximum((oo[:, 2] - zhi) / -dd[:, 2], t0), t0)
    t1 = np.where(near, np.minimum((oo[:, 2] - zlo) / -dd[:, 2], t1), t1)
    span = float((t1 - t0).max())
    steps = int(np.clip(np.ceil(span / step_m), 1, max_steps))
    s = np.linspace(0.0, 1.0, steps + 1)
    ts = t0[:, None] + (t1 - t0)[:, None] * s[None, :]  # (n, steps+1)
    px = oo[:, 0:1] + ts * dd[:, 0:1]
    py = oo[:, 1:2] + ts * dd[:, 1:2]
    f = oo[:, 2:3] + ts * dd[:, 2:3] - hf.height(px, py)  # ray height above the soil
    k = np.argmax(f <= 0.0, axis=1)  # first sample at or under the soil; t1 always is
    rows = np.arange(len(idx))
    km = np.maximum(k - 1, 0)
    hi, f_hi = ts[rows, k], f[rows, k]
    lo, f_lo = ts[rows, km], f[rows, km]
    for _ in range(refine):
        mid = 0.5 * (lo + hi)
        p = oo + mid[:, None] * dd
        f_mid = p[:, 2] - hf.height(p[:, 0], p[:, 1])
        under = f_mid <= 0.0
        hi, f_hi = np.where(under, mid, hi), np.where(under, f_mid, f_hi)
        lo, f_lo = np.where(under, lo, mid), np.where(under, f_lo, f_mid)
    # Secant step inside the last bracket: exact for a plane, sub-0.1 mm elsewhere.
    denom = f_lo - f_hi
    frac = np.where(np.abs(denom) > 1e-15, f_lo / np.where(denom == 0, 1, denom), 0.0)
    t[idx] = lo + np.clip(frac, 0.0, 1.0) * (hi - lo)
    return t


MAX_SPREAD_M = 0.25  # ray origins further apart than this are cast as separate bundles
RAY_BLOCK = 32  # rays culled together: a scan pattern's neighbours (or sorted rays) point close together
COHERENT_RAD = 0.05  # a block's median half-angle above this means the input is out of order: sort it


def intersect_ellipsoids(
    es: EllipsoidSet, o: np.ndarray, d: np.ndarray, t_max: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """First hit of each unit ray with any ellipsoid: (distance or NaN, ellipsoid index or -1)."""
    o = np.broadcast_to(o, d.shape)
    n = len(d)
    t_best = np.full(n, np.inf) if t_max is None else np.where(np.isnan(t_max), np.inf, t_max).astype(float)
    hit = np.full(n, -1, dtype=np.int64)
    if not len(es.centre) or not n:
        return np.where(hit >= 0, t_best, np.nan), hit
    # 1) owners (plants, weeds) whose bounding sphere the bundle can reach, and their parts.
    o0 = o.mean(axis=0)
    delta = o - o0
    spread = float(np.sqrt((delta * delta).sum(1).max()))
    if spread > MAX_SPREAD_M and n > 1:
        # Origins far apart (the robot starting its row over within one batch of rays): culling
        # inflates every sphere by the spread, so split the bundle along its widest axis instead.
        axis = int(np.argmax(np.ptp(o, axis=0)))
        order = np.argsort(o[:, axis], kind="stable")
        t_out = np.empty(n)
        for part in (order[: n // 2], order[n // 2:]):
            tp, hp = intersect_ellipsoids(es, o[part], d[part], None if t_max is None else t_max[part])
            t_out[part], hit[part] = tp, hp
        return t_out, hit
    cand = _owners_in_cone(es, o0, spread, d)
    parts = es.owner_ell[cand]
    part_idx = parts[parts >= 0]
    if not len(part_idx):
        return np.where(hit >= 0, t_best, np.nan), hit
    # A ray from o_i meets a sphere (c, r) only if the parallel ray from o0 passes within r + spread
    # of c, i.e. within the angle asin((r + spread) / |c - o0|) of the direction to c.
    u_part, cos_part = _angular_discs(es.centre[part_idx], es.radius[part_idx], o0, spread)
    # 2) blocks of RAY_BLOCK rays, each bounded by the cone around its mean direction, against every
    # part's angular disc: a (blocks x parts) matrix product and compare, in float32 with a margin.
    order, m, a_blk = _ray_blocks(d)
    a_part = np.arccos(np.clip(cos_part, -1.0, 1.0))
    sin_part = np.sqrt(np.maximum(1.0 - cos_part * cos_part, 0.0))
    thr = np.cos(a_blk)[:, None] * cos_part[None, :] - np.sin(a_blk)[:, None] * sin_part[None, :]
    thr[(a_blk[:, None] + a_part[None, :]) >= np.pi] = -2.0  # the cones overlap whatever the axes
    bi, pj = np.nonzero(m @ u_part.T >= thr)
    # 3) each ray of those blocks against the part's own disc.
    ri = (bi[:, None] * RAY_BLOCK + np.arange(RAY_BLOCK)).ravel()
    slot = np.repeat(pj, RAY_BLOCK)
    keep = ri < n
    ri, slot = order[ri[keep]], slot[keep]
    dT = np.ascontiguousarray(d.T, dtype=np.float32)
    ok = (np.take(dT, ri, axis=1) * np.take(u_part.T, slot, axis=1)).sum(axis=0) >= cos_part[slot]
    ri, ei = ri[ok], part_idx[slot[ok]]
    # 4) exact quadric in each ellipsoid's unit-sphere space: o' = A^-1 (o - c), d' = A^-1 d.
    G = np.take(es.A_inv_cols, ei, axis=1).reshape(3, 3, -1)
    dp = (G * np.take(np.ascontiguousarray(d.T), ri, axis=1)[None]).sum(axis=1)
    op = (G * np.take(np.ascontiguousarray(o.T), ri, axis=1)[None]).sum(axis=1) - np.take(es.A_inv_c, ei, axis=1)
    a = (dp * dp).sum(axis=0)
    b = (op * dp).sum(axis=0)
    c = (op * op).sum(axis=0) - 1.0
    disc = b * b - a * c
    ok = disc >= 0.0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    t_near = (-b - sq) / a
    t_far = (-b + sq) / a
    # A ray starting inside an ellipsoid (c < 0) leaves it at t_far; that still is a surface hit.
    t_hit = np.where(t_near > 1e-9, t_near, t_far)
    ok &= t_hit > 1e-9
    ri, ei, t_hit = ri[ok], ei[ok], t_hit[ok]
    if not len(ri):
        return np.where(hit >= 0, t_best, np.nan), hit
    # 5) nearest per ray (unbuffered minimum per ray index, then the part that attained it).
    before = t_best.copy()
    np.minimum.at(t_best, ri, t_hit)
    won = (t_hit == t_best[ri]) & (t_hit < before[ri])
    hit[ri[won]] = ei[won]
    return np.where(hit >= 0, t_best, np.nan), hit


def _ray_blocks(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group rays into blocks of RAY_BLOCK: (ray order, (B, 3) float32 block axes, (B,) half-angles).

    Rays come in scan order (a rosette's neighbours point ~1.5 deg apart over 32 rays); input in any
    other order is sorted by direction cell first, so the culling never depends on the caller.
    """
    n = len(d)
    order = np.arange(n)
    m, ang = _block_cones(d, order)
    if np.median(ang) > COHERENT_RAD:
        order = _direction_order(d)
        m, ang = _block_cones(d, order)
    return order, m, ang


def _block_cones(d: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(order)
    nb = -(-n // RAY_BLOCK)
    rows = order[np.minimum(np.arange(nb * RAY_BLOCK), n - 1)].reshape(nb, RAY_BLOCK)
    db = d[rows].astype(np.float32)
    m = db.sum(axis=1)
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
    cos = np.clip(np.einsum("bnk,bk->bn", db, m).min(axis=1), -1.0, 1.0)
    return m, np.arccos(cos) + 1e-3  # margin covers float32 rounding of the dot products


def _direction_order(d: np.ndarray, cell_rad: float = 0.035) -> np.ndarray:
    """Rays sorted by a ~2 deg cell of their direction around the bundle's mean (serpentine rows)."""
    m = d.sum(axis=0)
    norm = np.linalg.norm(m)
    if norm < 0.5 * len(d):  # rays all around: cells of the unit sphere's longitude and latitude
        u = np.floor((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / cell_rad).astype(np.int64)
        v = np.floor((np.arcsin(np.clip(d[:, 2], -1, 1)) + np.pi / 2) / cell_rad).astype(np.int64)
    else:
        m = m / norm
        e1 = np.cross(m, [1.0, 0.0, 0.0] if abs(m[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(m, e1)
        u = np.floor((d @ e1) / cell_rad).astype(np.int64)
        v = np.floor((d @ e2) / cell_rad).astype(np.int64)
    u -= u.min()
    v -= v.min()
    width = int(u.max()) + 1
    u = np.where(v % 2 == 1, width - 1 - u, u)
    return np.argsort(v * width + u, kind="stable")


def _angular_discs(centre: np.ndarray, radius: np.ndarray, o0: np.ndarray, spread: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Unit direction (float32) from o0 to each sphere and the cosine of its inflated angular radius.

    Spheres that contain o0 (after inflation) get cosine -1: every ray is a candidate.
    """
    v = centre - o0
    dist = np.linalg.norm(v, axis=1)
    reach = radius + spread
    u = v / np.maximum(dist, 1e-12)[:, None]
    sin = np.clip(reach / np.maximum(dist, 1e-12), 0.0, 1.0)
    cos = np.sqrt(1.0 - sin * sin) - 1e-4  # margin covers float32 rounding of the dot products
    cos[dist <= reach] = -1.0
    return u.astype(np.float32), cos.astype(np.float32)


def _owners_in_cone(es: EllipsoidSet, o0: np.ndarray, spread: float, d: np.ndarray) -> np.ndarray:
    """Owners whose bounding sphere can meet any ray of the bundle (origins within ``spread`` of o0).

    The bundle is bounded by the cone around its mean direction that holds every ray; a sphere
    (inflated by the origin spread) is kept when its angular extent reaches into that cone.
    """
    m = d.mean(axis=0)
    norm = np.linalg.norm(m)
    v = es.owner_centre - o0
    dist = np.linalg.norm(v, axis=1)
    reach = es.owner_radius + spread
    if norm < 0.5:  # rays all around: no useful cone
        return np.arange(es.n_owners)
    m = m / norm
    cone = float(np.arccos(np.clip(np.einsum("nk,k->n", d, m).min(), -1.0, 1.0)))
    ang = np.arccos(np.clip((v @ m) / np.maximum(dist, 1e-12), -1.0, 1.0))
    half = np.arcsin(np.clip(reach / np.maximum(dist, 1e-12), 0.0, 1.0))
    return np.nonzero((dist <= reach) | (ang - half <= cone))[0]


def ellipsoid_normals(es: EllipsoidSet, idx: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Outward unit normals of ellipsoids ``idx`` at surface ``points``: n = A^-T A^-1 (p - c)."""
    Ainv = es.A_inv[idx]
    u = np.einsum("pij,pj->pi", Ainv, points - es.centre[idx])
    n = np.einsum("pji,pj->pi", Ainv, u)
    return n / np.linalg.norm(n, axis=1, keepdims=True)
