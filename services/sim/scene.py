"""The virtual cabbage field: geometry, materials and lighting, built once from a `SimConfig`.

Both sensors read the same objects: the camera draws the exact silhouettes of the ellipsoids below
and textures the soil from the same height field the LiDAR rays hit. Every random draw comes from a
sub-stream of the config seed (plants, weeds, soil, ...), so the field is reproducible, and changing
one knob (say the weed density) leaves the other parts of the field as they were.

Plants are made of flattened ellipsoids (leaves, arranged by the golden angle like a real rosette)
and, from the heading stage on, an ellipsoidal head. Sizes follow a continuous growth stage in [0, 1]
mapped to four named stages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.sim.config import SimConfig
from services.sim.geometry import RigKinematics
from services.sim.raycast import EllipsoidSet, HeightField

STAGES = ("seedling", "rosette", "heading", "harvest")
STAGE_EDGES = (0.15, 0.45, 0.75)

PART_LEAF, PART_HEAD, PART_WEED, PART_TARGET = 0, 1, 2, 3
KIND_CABBAGE, KIND_WEED = 0, 1

GOLDEN_ANGLE = math.radians(137.508)

# Display-referred colours (BGR, 0-255) of the materials under the reference light.
_LEAF_OUTER = np.array([112, 132, 96], np.float32)  # glaucous blue-green
_LEAF_INNER = np.array([92, 160, 124], np.float32)  # younger, yellower
_HEAD = np.array([140, 196, 172], np.float32)  # pale, tightly wrapped leaves
_SOIL_DRY = np.array([98, 128, 160], np.float32)
_SOIL_WET = np.array([50, 64, 86], np.float32)
_WEED_BROAD = np.array([70, 150, 110], np.float32)
_WEED_GRASS = np.array([62, 150, 122], np.float32)
_STUBBLE = np.array([120, 178, 196], np.float32)


def stage_name(stage: float) -> str:
    """Name of the growth stage for a stage value in [0, 1]."""
    return STAGES[int(np.searchsorted(STAGE_EDGES, stage, side="right"))]


@dataclass
class PlantTruth:
    """Ground truth of one cabbage, in the world frame (metres)."""

    id: int
    name: str
    row: int
    stage: float
    stage_name: str
    base: np.ndarray  # stem at the soil
    head_centre: np.ndarray  # centre of the head; the stem apex before a head forms
    top: np.ndarray  # highest point of the plant
    has_head: bool
    radius_m: float  # canopy radius


@dataclass
class Parts:
    """Accumulates ellipsoids while the field is grown."""

    centre: list = field(default_factory=list)
    A: list = field(default_factory=list)
    owner: list = field(default_factory=list)
    part: list = field(default_factory=list)
    albedo: list = field(default_factory=list)
    nir: list = field(default_factory=list)
    ao: list = field(default_factory=list)

    def add(self, centre, A, owner, part, albedo, nir, ao) -> None:
        n = len(centre)
        self.centre.append(np.asarray(centre, float).reshape(n, 3))
        self.A.append(np.asarray(A, float).reshape(n, 3, 3))
        self.owner.append(np.full(n, owner, np.int64))
        self.part.append(np.full(n, part, np.int8))
        self.albedo.append(np.broadcast_to(np.asarray(albedo, np.float32), (n, 3)).copy())
        self.nir.append(np.broadcast_to(np.asarray(nir, np.float32), (n,)).copy())
        self.ao.append(np.broadcast_to(np.asarray(ao, np.float32), (n,)).copy())

    def stack(self, name: str) -> np.ndarray:
        parts = getattr(self, name)
        return np.concatenate(parts) if parts else np.zeros((0,))


def leaf_frames(
    start: np.ndarray, azimuth: np.ndarray, elevation: np.ndarray, length: np.ndarray,
    width: np.ndarray, thickness: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Centres (n, 3) and axis matrices (n, 3, 3) of flat ellipsoidal leaves.

    A leaf starts at ``start`` and points along azimuth/elevation; its columns are the half-length
    axis, the half-width axis (horizontal) and the half-thickness axis (the leaf normal).
    """
    ca, sa = np.cos(azimuth), np.sin(azimuth)
    ce, se = np.cos(elevation), np.sin(elevation)
    e1 = np.stack([ce * ca, ce * sa, se], -1)
    e2 = np.stack([-sa, ca, np.zeros_like(sa)], -1)
    e3 = np.cross(e1, e2)
    centre = start + 0.5 * length[:, None] * e1
    A = np.stack([e1 * (0.5 * length)[:, None], e2 * (0.5 * width)[:, None], e3 * (0.5 * thickness)[:, None]], -1)
    return centre, A


def _cabbage(rng: np.random.Generator, base: np.ndarray, s: float) -> dict:
    """Leaves and head of one cabbage at growth stage ``s``."""
    rc = (0.035 + 0.30 * s**1.1) * rng.uniform(0.88, 1.1)
    n = int(np.clip(round(4 + 12 * s + rng.normal(0, 1)), 3, 18))
    r_head = 0.0 if s < 0.42 else (0.03 + 0.085 * ((s - 0.42) / 0.58) ** 0.8) * rng.uniform(0.9, 1.1)
    q = np.linspace(0.0, 1.0, n)  # 0 outermost (oldest) .. 1 innermost (youngest)
    az = rng.uniform(0, 2 * np.pi) + GOLDEN_ANGLE * np.arange(n) + rng.normal(0, 0.14, n)
    a_out = math.radians(10 + 22 * (1 - s))
    a_in = math.radians(50 + 20 * s) if r_head > 0 else math.radians(40 + 10 * s)
    el = a_out + (a_in - a_out) * q**1.5 + rng.normal(0, math.radians(4), n)
    reach = rc * (1 - 0.55 * q) * rng.uniform(0.88, 1.05, n)
    rho0 = 0.004 + np.where(q > 0.6, 0.55 * r_head, 0.15 * r_head)
    length = np.clip((reach - rho0) / np.cos(el), 0.012, None)
    width = length * rng.uniform(0.72, 0.92, n)
    thick = np.full(n, 0.002 + 0.003 * s)
    z0 = 0.004 + (0.01 + 0.45 * r_head) * q
    start = base + np.stack([rho0 * np.cos(az), rho0 * np.sin(az), z0], -1)
    centre, A = leaf_frames(start, az, el, length, width, thick)
    tint = rng.normal(0, 6, 3).astype(np.float32)
    albedo = (1 - q[:, None]) * _LEAF_OUTER + q[:, None] * _LEAF_INNER + tint + rng.normal(0, 5, (n, 3))
    yellow = rng.random(n) < 0.06 * s  # the odd senescent outer leaf
    albedo[yellow & (q < 0.3)] = np.array([80, 165, 175], np.float32) + rng.normal(0, 6, 3)
    out = {
        "leaf": (centre, A, albedo.astype(np.float32), 0.62 + 0.35 * q),
        "rc": rc,
        "r_head": r_head,
        "apex": base + np.array([0.0, 0.0, 0.004 + 0.01 + 0.45 * r_head]),
    }
    if r_head > 0:
        hc = base + np.array([0.0, 0.0, 0.012 + 0.88 * r_head])
        yaw = rng.uniform(0, np.pi)
        R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        Ah = R @ np.diag([r_head, r_head * rng.uniform(0.93, 1.05), 0.88 * r_head])
        out["head"] = (hc, Ah, _HEAD + tint + rng.normal(0, 4, 3).astype(np.float32))
    return out


def _weed(rng: np.random.Generator, base: np.ndarray, seedling_like: bool) -> tuple:
    """Leaves of one weed: a seedling-like broadleaf rosette, a grass tuft or a low mat."""
    kind = "seedling" if seedling_like else rng.choice(["grass", "mat"])
    if kind == "seedling":
        n = int(rng.integers(2, 7))
        rc = rng.uniform(0.02, 0.065)
        az = rng.uniform(0, 2 * np.pi) + np.arange(n) * (np.pi if n == 2 else GOLDEN_ANGLE)
        el = rng.uniform(math.radians(15), math.radians(45), n)
        length = rc * rng.uniform(0.6, 1.0, n) / np.cos(el)
        width = length * rng.uniform(0.55, 0.9, n)
        start = np.repeat(base[None] + [0, 0, 0.004], n, 0)
        colour = _WEED_BROAD + rng.normal(0, 10, 3)
    elif kind == "grass":
        n = int(rng.integers(3, 9))
        az = rng.uniform(0, 2 * np.pi, n)
        el = rng.uniform(math.radians(30), math.radians(72), n)
        length = rng.uniform(0.04, 0.15, n)
        width = length * rng.uniform(0.06, 0.12, n)
        start = np.repeat(base[None] + [0, 0, 0.002], n, 0)
        colour = _WEED_GRASS + rng.normal(0, 10, 3)
    else:
        n = int(rng.integers(8, 18))
        r = rng.uniform(0.0, rng.uniform(0.03, 0.08), n)
        th = rng.uniform(0, 2 * np.pi, n)
        az = rng.uniform(0, 2 * np.pi, n)
        el = rng.uniform(math.radians(5), math.radians(30), n)
        length = rng.uniform(0.008, 0.02, n)
        width = length * rng.uniform(0.6, 1.0, n)
        start = base[None] + np.stack([r * np.cos(th), r * np.sin(th), np.full(n, 0.003)], -1)
        colour = _WEED_BROAD * np.float32(0.9) + rng.normal(0, 10, 3)
    centre, A = leaf_frames(start, az, el, length, width, np.full(n, 0.0015))
    return centre, A, (colour + rng.normal(0, 4, (n, 3))).astype(np.float32)


def _noise(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Smooth unit-variance noise with features about ``scale_px`` pixels across."""
    h, w = shape
    lh, lw = max(2, math.ceil(h / scale_px) + 2), max(2, math.ceil(w / scale_px) + 2)
    small = rng.standard_normal((lh, lw)).astype(np.float32)
    big = cv2.resize(small, (int(lw * scale_px), int(lh * scale_px)), interpolation=cv2.INTER_CUBIC)
    out = big[:h, :w]
    return (out - out.mean()) / (out.std() + 1e-6)


def _irradiance(normal: np.ndarray, sun_dir: np.ndarray, brightness: float, diffuse: float,
                shadow: np.ndarray | float = 0.0, ao: np.ndarray | float = 1.0) -> np.ndarray:
    """Relative light on a surface; 1.0 is flat open soil under a 45 degree sun."""
    norm = diffuse + (1 - diffuse) * math.sin(math.radians(45))
    cos = normal @ sun_dir
    direct = np.maximum(cos, 0.0) + 0.2 * np.maximum(-cos, 0.0)  # leaves let some light through
    return brightness * (diffuse * ao + (1 - diffuse) * direct * (1 - shadow)) / norm


@dataclass
class Scene:
    """Everything both sensors see. Build with `build_scene`."""

    config: SimConfig
    kin: RigKinematics
    hf: HeightField
    ell: EllipsoidSet
    part: np.ndarray  # (M,) PART_*
    lit: np.ndarray  # (M, 3) float32 BGR colour under the scene's light
    nir: np.ndarray  # (M,) reflectance at 905 nm, 0-1
    owner_kind: np.ndarray  # (O,) KIND_*
    owner_plant: np.ndarray  # (O,) index into `plants`, -1 for weeds
    plants: list[PlantTruth]
    texture: np.ndarray  # soil colour map, uint8 BGR, rows along world y, columns along world x
    tex_x0: float
    tex_y0: float
    tex_res: float
    soil_nir: float


def _field_extent(cfg: SimConfig) -> tuple[float, float, float, float]:
    f = cfg.field
    half = max((f.rows - 1) * f.row_spacing_m / 2 + 0.6, 1.9) + abs(cfg.robot.lateral_m)
    return -1.0, f.length_m + 1.0, -half, half


def _height_field(cfg: SimConfig, rng: np.random.Generator, row_y: np.ndarray) -> HeightField:
    f = cfg.field
    x0, x1, y0, y1 = _field_extent(cfg)
    res = f.height_field_mm / 1000
    nx, ny = math.ceil((x1 - x0) / res) + 1, math.ceil((y1 - y0) / res) + 1
    y = y0 + np.arange(ny) * res
    z = 0.008 * _noise(rng, (ny, nx), 0.8 / res) + 0.0015 * _noise(rng, (ny, nx), 0.02 / res)
    # Raised beds under the rows, furrows between them.
    d = np.min(np.abs(y[:, None] - row_y[None, :]), axis=1) if len(row_y) else np.zeros(ny)
    bed = 0.012 * np.cos(np.pi * np.clip(d / f.row_spacing_m, 0, 0.5) * 2)
    z += bed[:, None].astype(np.float32)
    # Clods: gaussian bumps in three size classes, scattered as impulses then blurred.
    area = (x1 - x0) * (y1 - y0)
    for radius, share in ((0.012, 0.6), (0.025, 0.3), (0.045, 0.1)):
        k = rng.poisson(f.clods_per_m2 * area * share)
        imp = np.zeros((ny, nx), np.float32)
        ix, iy = rng.integers(0, nx, k), rng.integers(0, ny, k)
        np.add.at(imp, (iy, ix), rng.uniform(0.35, 0.7, k).astype(np.float32))
        sigma = radius / res
        # A unit impulse blurred by a gaussian of sigma s peaks at 1/(2 pi s^2); rescale to height.
        bumps = cv2.GaussianBlur(imp, (0, 0), sigma) * (2 * np.pi * sigma**2) * radius
        z += bumps
    return HeightField(z=z.astype(np.float32), x0=x0, y0=y0, res=res)


def _shadow_polygons(ell: EllipsoidSet, sun: np.ndarray, ground_z: np.ndarray, k: int = 20) -> np.ndarray:
    """Outline (M, k, 2) of each ellipsoid's shadow on the soil, world x/y.

    Under parallel light the ellipsoid's outline is the image of the unit circle orthogonal to
    A^-1 s; each outline point slides along -s down to the soil height under the part.
    """
    dp = np.einsum("mij,j->mi", ell.A_inv, sun)
    e1, e2 = _orthonormal_pair(dp)
    th = np.linspace(0, 2 * np.pi, k, endpoint=False)
    u = np.cos(th)[None, :, None] * e1[:, None] + np.sin(th)[None, :, None] * e2[:, None]
    X = ell.centre[:, None] + np.einsum("mij,mkj->mki", ell.A, u)
    lift = (X[..., 2] - ground_z[:, None]) / sun[2]
    return X[..., :2] - lift[..., None] * sun[None, None, :2]


def _orthonormal_pair(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to each row of ``v`` and to each other."""
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    helper = np.where(np.abs(v[:, 0:1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(v, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(v, e1)


def _soil_texture(cfg: SimConfig, rng: np.random.Generator, hf: HeightField, ell: EllipsoidSet,
                  sun: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    f = cfg.field
    x0, x1, y0, y1 = _field_extent(cfg)
    res = f.soil_texture_mm / 1000
    w, h = math.ceil((x1 - x0) / res), math.ceil((y1 - y0) / res)
    # Moisture patches, mottling and grain.
    wet = np.clip(f.soil_wetness + 0.22 * _noise(rng, (h, w), 0.6 / res), 0, 1)[..., None]
    base = (1 - wet) * _SOIL_DRY + wet * _SOIL_WET
    mottle = 1 + 0.07 * _noise(rng, (h, w), 0.03 / res) + 0.06 * _noise(rng, (h, w), 0.006 / res)
    # Light on the relief: the same height field the LiDAR sees.
    gy, gx = np.gradient(hf.z, hf.res)
    n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    light = _irradiance(n.reshape(-1, 3), sun, cfg.sun.brightness, cfg.sun.diffuse).reshape(hf.z.shape)
    # Map the height-field grid onto the texture grid (different resolutions, same world window).
    light = cv2.resize(light.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    col = base * (mottle * light)[..., None]
    # Cast shadows of plants and weeds, soft at the edge.
    mask = np.zeros((h, w), np.uint8)
    if len(ell.centre):
        gz = hf.height(ell.centre[:, 0], ell.centre[:, 1])
        poly = _shadow_polygons(ell, sun, gz)
        px = np.round(((poly - [x0, y0]) / res) * 4).astype(np.int32)  # 2 fractional bits
        for poly in px:  # one call each: a single call fills overlaps even-odd, leaving holes
            cv2.fillPoly(mask, [poly], 255, lineType=cv2.LINE_AA, shift=2)
        mask = cv2.GaussianBlur(mask, (0, 0), 0.004 / res)
    shade = 1 - (1 - cfg.sun.diffuse) * 0.8 * (mask.astype(np.float32) / 255) * min(1.0, sun[2] * 3)
    col *= shade[..., None]
    tex = np.clip(col, 0, 255).astype(np.uint8)
    # Stones and bits of last season's stubble.
    area = (x1 - x0) * (y1 - y0)
    for _ in range(rng.poisson(12 * area)):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        r = max(1, int(rng.uniform(0.002, 0.007) / res))
        g = int(rng.uniform(110, 190))
        cv2.circle(tex, c, r, (g - 8, g, g + 6), -1, cv2.LINE_AA)
    for _ in range(rng.poisson(2.5 * area)):
        p = np.array([rng.integers(0, w), rng.integers(0, h)])
        a = rng.uniform(0, np.pi)
        q = p + (np.array([math.cos(a), math.sin(a)]) * rng.uniform(0.02, 0.09) / res).astype(int)
        cv2.line(tex, tuple(int(v) for v in p), tuple(int(v) for v in q),
                 tuple(float(v) for v in _STUBBLE * rng.uniform(0.7, 1.0)), max(1, int(0.0025 / res)), cv2.LINE_AA)
    return tex, x0, y0, res


def _self_shadow(ell: EllipsoidSet, sun: np.ndarray) -> np.ndarray:
    """Fraction (0-1) of each part in the shadow of the other parts of its own plant.

    Three probes per part (centre and along the midrib) look towards the sun; only the plant's own
    parts are tested, which keeps this (parts x parts-per-plant) instead of (parts x all parts).
    Shadows that neighbours cast on the soil are in the soil texture; neighbours shading each
    other's leaves are left out.
    """
    m = len(ell.centre)
    if not m:
        return np.zeros(0)
    probes = ell.centre[:, None] + np.array([0.0, 0.6, -0.6])[None, :, None] * ell.A[:, :, 0][:, None, :]
    o = probes.reshape(-1, 3) + 0.004 * sun  # (3m, 3)
    probe_part = np.repeat(np.arange(m), 3)
    others = ell.owner_ell[ell.owner[probe_part]]  # (3m, W) parts of the same plant
    pi = np.repeat(np.arange(len(o)), others.shape[1])
    ei = others.ravel()
    keep = (ei >= 0) & (ei != probe_part[pi])
    pi, ei = pi[keep], ei[keep]
    op = np.einsum("pij,pj->pi", ell.A_inv[ei], o[pi] - ell.centre[ei])
    dp = np.einsum("pij,j->pi", ell.A_inv[ei], sun)
    a = (dp * dp).sum(1)
    b = (op * dp).sum(1)
    c = (op * op).sum(1) - 1.0
    disc = b * b - a * c
    far = (-b + np.sqrt(np.maximum(disc, 0.0))) / a
    blocked = (disc >= 0) & (far > 0)  # the sunward ray crosses that part
    hit = np.zeros(len(o), bool)
    hit[pi[blocked]] = True
    return hit.reshape(m, 3).mean(axis=1)


def build_scene(cfg: SimConfig) -> Scene:
    """Grow the field of ``cfg``: deterministic for a given config (seed included)."""
    f = cfg.field
    ss = np.random.SeedSequence(cfg.seed)
    rng_plants, rng_weeds, rng_ground, rng_soil = (np.random.default_rng(s) for s in ss.spawn(4))
    row_y = (np.arange(f.rows) - (f.rows - 1) / 2) * f.row_spacing_m
    hf = _height_field(cfg, rng_ground, row_y)
    parts = Parts()
    owner_kind: list[int] = []
    owner_plant: list[int] = []
    plants: list[PlantTruth] = []
    n_per_row = int(f.length_m / f.in_row_spacing_m)
    for r, y in enumerate(row_y):
        phase = rng_plants.uniform(0, f.in_row_spacing_m)
        for i in range(n_per_row):
            x = phase + i * f.in_row_spacing_m + rng_plants.normal(0, f.position_jitter_m)
            yy = y + rng_plants.normal(0, f.position_jitter_m * 0.6)
            s = float(np.clip(f.stage + rng_plants.normal(0, f.stage_spread), 0, 1))
            if rng_plants.random() < f.missing_fraction or not (0.1 < x < f.length_m - 0.1):
                continue
            base = np.array([x, yy, float(hf.height(np.array(x), np.array(yy)))])
            c = _cabbage(rng_plants, base, s)
            oid = len(owner_kind)
            lc, lA, lalb, lao = c["leaf"]
            parts.add(lc, lA, oid, PART_LEAF, lalb, 0.50, lao)
            top_z = lc[:, 2] + np.linalg.norm(lA[:, 2, :], axis=1)
            top_i = int(np.argmax(top_z))
            if "head" in c:
                hc, hA, halb = c["head"]
                parts.add(hc[None], hA[None], oid, PART_HEAD, halb, 0.55, 0.95)
                head_top = hc[2] + np.linalg.norm(hA[2, :])
            else:
                hc, head_top = c["apex"], -np.inf
            if head_top >= top_z[top_i]:
                top = hc + np.array([0.0, 0.0, head_top - hc[2]])
            else:
                a3 = lA[top_i, 2, :]
                top = lc[top_i] + lA[top_i] @ (a3 / np.linalg.norm(a3))
            plants.append(PlantTruth(
                id=len(plants), name=f"r{r}p{i:03d}", row=r, stage=s, stage_name=stage_name(s),
                base=base, head_centre=np.asarray(hc, float), top=np.asarray(top, float),
                has_head="head" in c, radius_m=float(c["rc"]),
            ))
            owner_kind.append(KIND_CABBAGE)
            owner_plant.append(len(plants) - 1)
    _, _, y0, y1 = _field_extent(cfg)
    n_weeds = rng_weeds.poisson(f.weeds_per_m2 * f.length_m * (y1 - y0))
    wx = rng_weeds.uniform(0.0, f.length_m, n_weeds)
    wy = rng_weeds.uniform(y0, y1, n_weeds)
    wz = hf.height(wx, wy)
    for k in range(n_weeds):
        centre, A, albedo = _weed(rng_weeds, np.array([wx[k], wy[k], wz[k]]),
                                  bool(rng_weeds.random() < f.seedling_like_weed_fraction))
        parts.add(centre, A, len(owner_kind), PART_WEED, albedo, 0.45, 0.85)
        owner_kind.append(KIND_WEED)
        owner_plant.append(-1)
    return assemble_scene(cfg, hf, parts, owner_kind, owner_plant, plants, rng_soil)


def assemble_scene(cfg: SimConfig, hf: HeightField, parts: Parts, owner_kind: list[int],
                   owner_plant: list[int], plants: list[PlantTruth], rng_soil: np.random.Generator) -> Scene:
    """Light the parts (sun, self-shadow, ambient occlusion), bake the soil texture, make the Scene."""
    ell = EllipsoidSet(centre=parts.stack("centre").reshape(-1, 3), A=parts.stack("A").reshape(-1, 3, 3),
                       owner=parts.stack("owner").astype(np.int64), n_owners=len(owner_kind))
    sun = cfg.sun.direction()
    normal = ell.A[:, :, 2] / np.linalg.norm(ell.A[:, :, 2], axis=1, keepdims=True) if len(ell.centre) else np.zeros((0, 3))
    normal *= np.sign(normal[:, 2:3] + 1e-12)  # the upper face is the lit one
    part = parts.stack("part").astype(np.int8)
    normal[part == PART_HEAD] = np.array([0.0, 0.0, 1.0])  # a head's mean lit face points up
    shadow = _self_shadow(ell, sun)
    light = _irradiance(normal, sun, cfg.sun.brightness, cfg.sun.diffuse, shadow, parts.stack("ao"))
    lit = (parts.stack("albedo").reshape(-1, 3) * light[:, None]).astype(np.float32)
    tex, tx0, ty0, tres = _soil_texture(cfg, rng_soil, hf, ell, sun)
    return Scene(
        config=cfg, kin=RigKinematics(cfg.rig, cfg.robot, cfg.field.length_m), hf=hf, ell=ell, part=part,
        lit=lit.reshape(-1, 3), nir=parts.stack("nir").astype(np.float32), owner_kind=np.array(owner_kind, np.int8),
        owner_plant=np.array(owner_plant, np.int64), plants=plants, texture=tex, tex_x0=tx0,
        tex_y0=ty0, tex_res=tres, soil_nir=0.28 - 0.14 * cfg.field.soil_wetness,
    )
