"""``cabbage bench calib``: the calibration figures measured in one run.

Intrinsics on OpenCV's left*.jpg samples (when Debian's opencv-doc is installed) against OpenCV's
published result; extrinsics on the simulator's still field from initial guesses a fixed rotation
and translation off the truth in several directions, with errors, residual, confidence and time.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples/data")


def bench_intrinsics() -> dict | None:
    """Our calibration of OpenCV's samples next to OpenCV's own (None when they are not installed)."""
    import cv2

    from services.calib.intrinsics import Board, calibrate_folder

    ref_path = OPENCV_DATA / "left_intrinsics.yml"
    if not ref_path.exists() or not (OPENCV_DATA / "left01.jpg").exists():
        return None
    fs = cv2.FileStorage(str(ref_path), cv2.FILE_STORAGE_READ)
    K_ref, rms_ref = fs.getNode("camera_matrix").mat(), fs.getNode("avg_reprojection_error").real()
    fs.release()
    t0 = time.perf_counter()
    res = calibrate_folder(OPENCV_DATA, Board(9, 6, 0.025), pattern="left[0-9][0-9].jpg")
    dt = time.perf_counter() - t0
    names = ("fx", "fy", "cx", "cy")
    ours = (res.K[0, 0], res.K[1, 1], res.K[0, 2], res.K[1, 2])
    ref = (K_ref[0, 0], K_ref[1, 1], K_ref[0, 2], K_ref[1, 2])
    return {"views": len(res.accepted), "rms_px": res.rms_px, "rms_ref_px": rms_ref, "seconds": dt,
            **{n: (float(o), float(r)) for n, o, r in zip(names, ours, ref)}}


def bench_extrinsics(seconds: float, scene_seed: int, init_seeds: list[int], angle_deg: float,
                     offset_m: float) -> tuple[dict, list[dict]]:
    """One simulated still scene, calibrated from each initial guess; returns (scene facts, rows)."""
    from services.calib.extrinsics import calibrate_extrinsic, cloud_edges, image_edges, rotation_angle_deg
    from services.calib.simdata import make_sim_data, perturb

    t0 = time.perf_counter()
    data = make_sim_data(seconds=seconds, seed=scene_seed)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    edges = cloud_edges(data.xyz)
    t_edges = time.perf_counter() - t0
    t0 = time.perf_counter()
    ie = image_edges(data.image)
    t_img = time.perf_counter() - t0
    scene = {"points": len(data.xyz), "edge_points": edges.counts(), "cell_deg": edges.res_deg,
             "sim_s": t_sim, "cloud_edges_s": t_edges, "image_edges_s": t_img}
    rows = []
    for s in init_seeds:
        init = perturb(data.truth, angle_deg, offset_m, seed=s)
        t0 = time.perf_counter()
        res = calibrate_extrinsic(edges, ie, data.camera, init)
        dt = time.perf_counter() - t0
        rows.append({"init_seed": s,
                     "rot_err_deg": rotation_angle_deg(res.extrinsic.R @ data.truth.R.T),
                     "trans_err_m": float(np.linalg.norm(res.extrinsic.t - data.truth.t)),
                     "residual_px": res.residual_px, "inliers": res.inlier_fraction,
                     "confidence": res.confidence, "spread_deg": res.spread_rot_deg,
                     "spread_m": res.spread_t_m, "seconds": dt})
    return scene, rows


def run(args) -> int:
    """Print both benches as tables."""
    from rich.console import Console
    from rich.table import Table

    con = Console(width=120)
    intr = bench_intrinsics()
    if intr is None:
        con.print(f"intrinsics: OpenCV samples not in {OPENCV_DATA} (apt-get install -y opencv-doc); skipped")
    else:
        t = Table(title=f"intrinsics, OpenCV left*.jpg ({intr['views']} views, {intr['seconds']:.2f} s)")
        for c in ("", "ours", "OpenCV", "difference"):
            t.add_column(c, justify="right")
        for n in ("fx", "fy", "cx", "cy"):
            o, r = intr[n]
            t.add_row(n, f"{o:.3f}", f"{r:.3f}", f"{o - r:+.3f}")
        t.add_row("RMS px", f"{intr['rms_px']:.4f}", f"{intr['rms_ref_px']:.4f}", "")
        con.print(t)
    seeds = list(range(1, args.guesses + 1))
    scene, rows = bench_extrinsics(args.seconds, args.scene_seed, seeds, args.init_deg, args.init_m)
    con.print(f"simulated field seed {args.scene_seed}: {scene['points']} points ({args.seconds:g} s of Mid-40), "
              f"3D edge points {scene['edge_points']} at {scene['cell_deg']:.3f} deg cells; "
              f"sim {scene['sim_s']:.1f} s, cloud edges {scene['cloud_edges_s']:.2f} s, "
              f"image edges {scene['image_edges_s']:.2f} s")
    t = Table(title=f"extrinsics from guesses {args.init_deg:g} deg and {100 * args.init_m:g} cm off")
    for c in ("guess", "rotation err deg", "translation err cm", "residual px", "inliers %", "confidence",
              "spread deg / cm", "seconds"):
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(str(r["init_seed"]), f"{r['rot_err_deg']:.3f}", f"{100 * r['trans_err_m']:.2f}",
                  f"{r['residual_px']:.3f}", f"{100 * r['inliers']:.1f}", f"{r['confidence']:.3f}",
                  f"{r['spread_deg']:.3f} / {100 * r['spread_m']:.2f}", f"{r['seconds']:.1f}")
    con.print(t)
    con.print(f"worst: {max(r['rot_err_deg'] for r in rows):.3f} deg, "
              f"{100 * max(r['trans_err_m'] for r in rows):.2f} cm; median time "
              f"{statistics.median(r['seconds'] for r in rows):.1f} s per calibration")
    return 0
