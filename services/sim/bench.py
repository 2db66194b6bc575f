"""``cabbage bench sim``: frame render time, ray-casting rate, scan coverage, scene build time, and
how far a colour-threshold detector gets on the frames (precision/recall against the truth boxes).

Times are medians over repeats, wall clock and process CPU side by side (on a shared machine the
wall time includes waiting for a core; the CPU time is what the work costs). The ray caster is also
run against a brute-force caster (every ray against every ellipsoid) on the same rays: the ratio
and the agreement of the two are reported.
"""

from __future__ import annotations

import os
import time

import numpy as np

from services.sim.config import SimConfig
from services.sim.raycast import intersect_ellipsoids

FOV_DEG = 38.4


def scan_coverage(dirs: np.ndarray, cell_deg: float = 0.2, fov_deg: float = FOV_DEG) -> tuple[float, float]:
    """Share of the circular field of view's cells (``cell_deg`` square, angular offsets from the x
    axis) that hold at least one ray, and the largest off-axis angle of any ray (degrees)."""
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    theta = np.degrees(np.arccos(np.clip(d[:, 0], -1, 1)))
    psi = np.arctan2(d[:, 2], d[:, 1])
    ay, az = theta * np.cos(psi), theta * np.sin(psi)
    half = fov_deg / 2
    n = int(np.ceil(half / cell_deg))
    cy = (np.arange(-n, n) + 0.5) * cell_deg
    gy, gz = np.meshgrid(cy, cy)
    inside = np.hypot(gy, gz) <= half
    iy = np.clip(np.floor(ay / cell_deg).astype(int) + n, 0, 2 * n - 1)
    iz = np.clip(np.floor(az / cell_deg).astype(int) + n, 0, 2 * n - 1)
    hit = np.zeros((2 * n, 2 * n), bool)
    hit[iz, iy] = True
    return float((hit & inside).sum() / inside.sum()), float(theta.max())


def _brute_ellipsoids(es, o, d, chunk: int = 200):
    """Reference caster: every ray against every ellipsoid, no culling."""
    t_out = np.full(len(d), np.nan)
    idx = np.full(len(d), -1)
    for s in range(0, len(d), chunk):
        dd = d[s:s + chunk]
        op = np.einsum("mij,mj->mi", es.A_inv, o - es.centre)  # (M, 3), same origin for the chunk
        dp = np.einsum("mij,nj->nmi", es.A_inv, dd)  # (n, M, 3)
        a = (dp * dp).sum(-1)
        b = (dp * op[None]).sum(-1)
        c = (op * op).sum(-1)[None] - 1.0
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a
        t = np.where((disc >= 0) & (t > 1e-9), t, np.inf)
        k = np.argmin(t, axis=1)
        best = t[np.arange(len(dd)), k]
        t_out[s:s + chunk] = np.where(np.isfinite(best), best, np.nan)
        idx[s:s + chunk] = np.where(np.isfinite(best), k, -1)
    return t_out, idx


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix of xyxy boxes a (n, 4) and b (m, 4)."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    return inter / (area_a[:, None] + area_b[None, :] - inter + 1e-9)


def green_blob_boxes(bgr: np.ndarray, min_area_px: int = 60) -> np.ndarray:
    """A colour-threshold 'detector': excess green (2G - R - B) blobs as boxes, xyxy (n, 4).

    The yardstick for how hard the frames are: if this found every cabbage, a learned detector would
    have nothing to learn.
    """
    import cv2

    b, g, r = (bgr[..., k].astype(np.int16) for k in range(3))
    mask = ((2 * g - r - b) > 20).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    _, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = stats[1:, cv2.CC_STAT_AREA] >= min_area_px
    s = stats[1:][keep]
    return np.column_stack([s[:, 0], s[:, 1], s[:, 0] + s[:, 2], s[:, 1] + s[:, 3]]).astype(float)


def naive_detector_score(frames: int = 12, seed: int = 0, imgsz: int = 640, iou: float = 0.5) -> dict:
    """Precision and recall of `green_blob_boxes` against the labelled truth boxes on dataset-like frames."""
    from services.sim.dataset import random_effects, random_scene_config
    from services.sim.render import CameraRenderer
    from services.sim.scene import build_scene
    from services.sim.sim import labelled_boxes

    rng = np.random.default_rng(np.random.SeedSequence([seed, 77]))
    tp = fp = fn = 0
    for _ in range(frames):
        cfg = random_scene_config(rng, seed=int(rng.integers(0, 2**31)), soil_texture_mm=5.0)
        scene = build_scene(cfg)
        K = cfg.rig.intrinsics
        r = CameraRenderer(scene, K.scaled(imgsz / max(K.width, K.height)))
        f = r.render(float(rng.uniform(0, 3)), effects=random_effects(rng))
        scale2 = (imgsz / max(K.width, K.height)) ** 2
        truth = np.array([b.xyxy for b in labelled_boxes(f, min_visible_px=max(1, int(150 * scale2)))]).reshape(-1, 4)
        found = green_blob_boxes(f.bgr)
        if len(truth) and len(found):
            m = _iou(found, truth)
            used = np.zeros(len(truth), bool)
            for i in np.argsort(-m.max(axis=1)):  # greedy, best overlaps first
                cand = np.where(used, -1.0, m[i])
                j = int(cand.argmax())
                if cand[j] >= iou:
                    used[j] = True
                    tp += 1
                else:
                    fp += 1
            fn += int((~used).sum())
        else:
            fp += len(found)
            fn += len(truth)
    return {"naive_frames": frames, "naive_precision": tp / max(tp + fp, 1), "naive_recall": tp / max(tp + fn, 1),
            "naive_truth_boxes": tp + fn}


def _median_times(fn, repeat: int) -> tuple[float, float]:
    wall, cpu = [], []
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu))


def run_bench(frames: int = 15, rays: int = 10_000, repeat: int = 15, seed: int = 0, stage: float = 0.6) -> dict:
    """Measure and return the figures (also printed by the CLI)."""
    from services.lidar.virtual import rosette_directions
    from services.sim.sim import FieldSim, ScenePointSource

    out: dict = {"load_avg_1min": os.getloadavg()[0], "cpus": os.cpu_count()}
    cfg = SimConfig.model_validate({"seed": seed, "field": {"stage": stage}})
    w = time.perf_counter()
    sim = FieldSim(cfg)
    out["scene_build_s"] = time.perf_counter() - w
    out["scene_ellipsoids"] = len(sim.scene.ell.centre)
    r = sim.renderer
    r.render(1.0)  # warm caches
    ts = iter(np.linspace(1.0, 4.0, frames * 2 + 2))
    out["render_1624x1240_wall_ms"], out["render_1624x1240_cpu_ms"] = (
        1e3 * v for v in _median_times(lambda: r.render(next(ts)), frames))
    from services.sim.render import CameraRenderer

    small = CameraRenderer(sim.scene, cfg.rig.intrinsics.scaled(640 / 1624))
    out["render_640_wall_ms"], out["render_640_cpu_ms"] = (
        1e3 * v for v in _median_times(lambda: small.render(next(ts)), frames))
    src = ScenePointSource(sim)
    t_ns = 2_000_000_000 + np.arange(rays, dtype=np.int64) * 10_000
    dirs = rosette_directions((t_ns - t_ns[0]) * 1e-9)
    wall, cpu = _median_times(lambda: src.cast(dirs, t_ns), repeat)
    out["cast_rays"] = rays
    out["cast_wall_ms"], out["cast_cpu_ms"] = wall * 1e3, cpu * 1e3
    out["rays_per_s_wall"], out["rays_per_s_cpu"] = rays / wall, rays / cpu
    # Side by side: culled caster against brute force, one origin, same rays.
    nb = min(rays, 2000)
    o = sim.kin.lidar_origin(2.0)
    dw = np.einsum("nj,ij->ni", dirs[:nb], sim.kin.R_world_lidar)
    wf, _ = _median_times(lambda: intersect_ellipsoids(sim.scene.ell, o, dw), 5)
    wb, _ = _median_times(lambda: _brute_ellipsoids(sim.scene.ell, o, dw), 1)
    tf, _ = intersect_ellipsoids(sim.scene.ell, o, dw)
    tb, _ = _brute_ellipsoids(sim.scene.ell, o, dw)
    same = np.isclose(np.nan_to_num(tf, nan=-1), np.nan_to_num(tb, nan=-1), atol=1e-9)
    out["brute_vs_culled_speedup"] = wb / wf
    out["brute_vs_culled_agree"] = float(same.mean())
    out.update(naive_detector_score(frames=12, seed=seed))
    for dur in (0.1, 0.5, 1.0):
        t = np.arange(int(dur * 100_000)) * 1e-5
        cov, tmax = scan_coverage(rosette_directions(t))
        out[f"coverage_{dur:g}s_0.2deg"] = cov
        out[f"coverage_{dur:g}s_0.5deg"] = scan_coverage(rosette_directions(t), 0.5)[0]
        out["max_off_axis_deg"] = max(out.get("max_off_axis_deg", 0.0), tmax)
    return out
