"""Extrinsics: 3D edges on shapes with known outlines, the whole calibration on the simulator's
field from a guess 3 degrees and 5 cm off, and clear errors for unusable input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.calib.errors import EdgeExtractionError, InitialGuessError
from services.calib.extrinsics import (
    calibrate_extrinsic,
    cloud_edges,
    depth_edges,
    image_edges,
    plane_edges,
    project_points,
    rotation_angle_deg,
    rotvec_to_matrix,
)
from services.calib.simdata import perturb
from services.fusion.calib_io import (
    LIDAR_TO_OPTICAL,
    CalibrationError,
    CameraInfo,
    Extrinsic,
    extrinsic_from_yaml,
)


def _rays(n: int, half_deg: float, seed: int = 0) -> np.ndarray:
    """Random unit rays within a cone of ``half_deg`` around the LiDAR x axis."""
    rng = np.random.default_rng(seed)
    a = np.radians(rng.uniform(-half_deg, half_deg, (n, 2)))
    d = np.stack([np.ones(n), np.tan(a[:, 0]), np.tan(a[:, 1])], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_depth_edges_trace_the_outline_of_a_near_board():
    # A 0.4 m square board 2 m ahead in front of a wall at 4 m: the edge points are the board's rim.
    d = _rays(200_000, 12.0)
    t_wall = 4.0 / d[:, 0]
    t_board = 2.0 / d[:, 0]
    hit = t_board[:, None] * d
    on_board = (np.abs(hit[:, 1]) < 0.2) & (np.abs(hit[:, 2]) < 0.2)
    xyz = np.where(on_board[:, None], hit, t_wall[:, None] * d)
    pts, res = depth_edges(xyz)
    assert 0.05 < res < 0.3
    assert len(pts) > 50
    assert np.allclose(pts[:, 0], 2.0, atol=1e-6)  # only the nearer surface
    rim = np.maximum(np.abs(pts[:, 1]), np.abs(pts[:, 2]))
    cell_m = 2.0 * math.radians(res)
    err = np.abs(rim - 0.2)
    # the foreground point nearest the jump lies a fraction of a cell inside the true rim
    # (measured: median 0.14 cell, 99th percentile 0.9 cell)
    assert np.median(err) < 0.3 * cell_m and err.max() < 2 * cell_m, (np.median(err), err.max(), cell_m)
    # four sides all represented
    assert min((pts[:, 1] > 0.19).sum(), (pts[:, 1] < -0.19).sum(), (pts[:, 2] > 0.19).sum(),
               (pts[:, 2] < -0.19).sum()) > 5


def test_plane_edges_find_where_two_walls_meet():
    # Two walls meeting along the vertical line x = 3, y = 0, at 90 degrees (a room corner).
    rng = np.random.default_rng(1)
    n = 20_000
    z = rng.uniform(-0.5, 0.5, n)
    s = rng.uniform(0.0, 1.0, n)
    wall_a = np.stack([np.full(n, 3.0), s - 1.0, z], axis=1)  # x = 3, y in [-1, 0]
    wall_b = np.stack([3.0 - s, np.zeros(n), z], axis=1)  # y = 0, x in [2, 3]
    xyz = np.vstack([wall_a, wall_b]) + rng.normal(0, 0.005, (2 * n, 3))
    pts = plane_edges(xyz, voxel_m=1.0)
    assert len(pts) > 20
    off = np.hypot(pts[:, 0] - 3.0, pts[:, 1])
    assert off.max() < 0.02, off.max()
    assert pts[:, 2].min() < -0.3 and pts[:, 2].max() > 0.3  # the whole height of the corner


def test_single_plane_gives_no_plane_edges():
    rng = np.random.default_rng(2)
    xyz = np.stack([rng.uniform(1, 3, 20_000), rng.uniform(-1, 1, 20_000), np.full(20_000, -0.9)], axis=1)
    assert len(plane_edges(xyz)) == 0


def test_sim_field_recovers_extrinsic_from_3deg_5cm(sim_data):
    d = sim_data
    assert rotation_angle_deg(d.init.R @ d.truth.R.T) == pytest.approx(3.0, abs=1e-6)
    assert np.linalg.norm(d.init.t - d.truth.t) == pytest.approx(0.05, abs=2e-3)
    edges = cloud_edges(d.xyz)
    res = calibrate_extrinsic(edges, image_edges(d.image), d.camera, d.init)
    rot = rotation_angle_deg(res.extrinsic.R @ d.truth.R.T)
    dt = float(np.linalg.norm(res.extrinsic.t - d.truth.t))
    assert rot < 0.2, res.summary()
    assert dt < 0.02, res.summary()
    assert res.inlier_fraction > 0.6 and 0.3 < res.confidence <= 1.0
    assert res.residual_px < 2.0
    # the spread of near-equal restarts bounds the error in practice: it must be reported and small
    assert 0.0 <= res.spread_rot_deg < 0.2 and 0.0 <= res.spread_t_m < 0.02


def test_guess_looking_away_is_refused(sim_data):
    d = sim_data
    away = Extrinsic(rotvec_to_matrix(np.array([0.0, math.pi, 0.0])) @ d.truth.R, d.truth.t)
    edges = cloud_edges(d.xyz[::20], planes=False)
    with pytest.raises(InitialGuessError, match="project into the image") as info:
        calibrate_extrinsic(edges, image_edges(d.image), d.camera, away, source="init.yaml")
    assert info.value.source == "init.yaml"


def test_singular_rotation_in_the_guess_file_is_refused():
    text = "rotation: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 0]}\ntranslation: [0, 0, 0]\n"
    with pytest.raises(CalibrationError, match="not orthonormal") as info:
        extrinsic_from_yaml(text, "init.yaml")
    assert info.value.source == "init.yaml"


def test_featureless_image_and_edgeless_cloud_are_refused():
    with pytest.raises(EdgeExtractionError, match="no gradients|no edges"):
        image_edges(np.full((120, 160, 3), 90, np.uint8))
    flat = np.stack([np.full(5000, 2.0), np.linspace(-1, 1, 5000), np.linspace(-1, 1, 5000)[::-1]], 1)
    edges = cloud_edges(flat)
    cam = CameraInfo(160, 120, np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]]), np.zeros(5))
    img = np.zeros((120, 160), np.uint8)
    img[:, 80:] = 200
    with pytest.raises(EdgeExtractionError, match="3D edge points"):
        calibrate_extrinsic(edges, image_edges(img), cam, Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3)))


def test_projection_matches_opencv_with_distortion():
    import cv2

    rng = np.random.default_rng(3)
    p = np.column_stack([rng.uniform(-1, 1, (200, 2)), rng.uniform(1, 4, 200)])
    K = np.array([[800.0, 0, 320], [0, 790.0, 240], [0, 0, 1]])
    D = np.array([-0.25, 0.08, 0.001, -0.0005, -0.01])
    cam = CameraInfo(640, 480, K, D)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, D)
    np.testing.assert_allclose(project_points(p, cam), ref.reshape(-1, 2), atol=1e-6)
    assert np.isnan(project_points(np.array([[0.0, 0.0, -1.0]]), cam)).all()


def test_perturb_is_exact():
    base = Extrinsic(LIDAR_TO_OPTICAL, np.array([0.0, -0.02, -0.07]))
    p = perturb(base, 3.0, 0.05, seed=7)
    assert rotation_angle_deg(p.R @ base.R.T) == pytest.approx(3.0)


@pytest.mark.slow
@pytest.mark.parametrize("init_seed", [2, 3, 4, 5, 6, 7])
def test_sim_field_other_initial_guesses(sim_data, init_seed):
    """The same field from guesses 3 degrees and 5 cm off in other directions."""
    d = sim_data
    init = perturb(d.truth, 3.0, 0.05, seed=init_seed)
    res = calibrate_extrinsic(cloud_edges(d.xyz), image_edges(d.image), d.camera, init)
    assert rotation_angle_deg(res.extrinsic.R @ d.truth.R.T) < 0.2, res.summary()
    assert np.linalg.norm(res.extrinsic.t - d.truth.t) < 0.02, res.summary()


def test_result_yaml_round_trip(sim_data, tmp_path):
    """What the tool writes for the extrinsic reads back to the same transform (and the init too)."""
    from services.fusion.calib_io import read_extrinsic, write_extrinsic

    for ext in (sim_data.truth, sim_data.init):
        write_extrinsic(tmp_path / "e.yaml", ext)
        back = read_extrinsic(tmp_path / "e.yaml")
        np.testing.assert_array_equal(back.R, ext.R)
        np.testing.assert_array_equal(back.t, ext.t)


@pytest.mark.parametrize("D", [np.zeros(5), np.array([-0.25, 0.08, 0.001, -0.0005, -0.01])])
def test_grid_costs_agree_with_the_reference_projection(D):
    """The float32 batched path of the grid searches against project_points + sample, with and
    without distortion."""
    from services.calib.extrinsics import _grid_costs

    rng = np.random.default_rng(5)
    img = np.zeros((240, 320), np.uint8)
    img[60:180, 100:220] = 200
    ie = image_edges(img, min_length_px=10)
    cam = CameraInfo(320, 240, np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]), D)
    pts = np.column_stack([rng.uniform(-0.6, 0.6, (400, 2)), rng.uniform(1.0, 3.0, 400)])
    Rs = rotvec_to_matrix(np.radians(rng.uniform(-3, 3, (20, 3))))
    ts = rng.uniform(-0.05, 0.05, (20, 3))
    got = _grid_costs(Rs, ts, pts, cam, ie, 15.0)
    want = [ie.sample(project_points(pts @ R.T + t, cam), 15.0).mean() for R, t in zip(Rs, ts)]
    np.testing.assert_allclose(got, want, atol=2e-3)


def test_a_fit_far_beyond_the_searched_range_has_no_confidence():
    """A cloud and an image that have nothing to do with each other: the fit wanders off (tens of
    degrees, hundreds of metres) where every edge point shrinks onto a few pixels, and scored a
    confidence of up to 0.98 there. Beyond the range searched it is 0, and the summary says why."""
    import cv2

    cam = CameraInfo(160, 120, np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]]), np.zeros(5))
    init = Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3))
    edges = cloud_edges(np.random.default_rng(0).normal([5, 0, 0], [1, 1, 1], (2000, 3)))
    img = cv2.GaussianBlur(np.random.default_rng(8).integers(0, 255, (120, 160, 3), dtype=np.uint8), (0, 0), 3)
    r = calibrate_extrinsic(edges, image_edges(img), cam, init)
    assert rotation_angle_deg(r.extrinsic.R @ init.R.T) > 7 or np.linalg.norm(r.extrinsic.t) > 0.13
    assert r.confidence == 0.0 and "beyond the 5 deg and 8 cm searched" in r.summary()
