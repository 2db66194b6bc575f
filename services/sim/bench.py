"""``cabbage bench sim``: frame render time, ray-casting rate, scan coverage, scene build time.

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
    for dur in (0.1, 0.5, 1.0):
        t = np.arange(int(dur * 100_000)) * 1e-5
        cov, tmax = scan_coverage(rosette_directions(t))
        out[f"coverage_{dur:g}s_0.2deg"] = cov
        out[f"coverage_{dur:g}s_0.5deg"] = scan_coverage(rosette_directions(t), 0.5)[0]
        out["max_off_axis_deg"] = max(out.get("max_off_axis_deg", 0.0), tmax)
    return out
