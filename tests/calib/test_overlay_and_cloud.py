"""The depth overlay, and the cloud sources: accumulator, .npy, PCD and a real .lvx recording."""

from __future__ import annotations

import numpy as np
import pytest

from services.calib.cloud import CloudAccumulator, load_cloud, read_lvx_points
from services.calib.errors import CalibInputError
from services.calib.overlay import depth_colours, render_overlay
from services.calib.pcd import write_pcd
from services.fusion.calib_io import LIDAR_TO_OPTICAL, CameraInfo, Extrinsic

CAM = CameraInfo(200, 100, np.array([[100.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]]), np.zeros(5))
EXT = Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3))


def test_overlay_puts_each_point_at_its_pixel_in_its_depth_colour():
    img = np.zeros((100, 200, 3), np.uint8)
    # LiDAR x forward: (2, 0, 0) lands on the principal point; (4, -0.4, 0) 10 px to the right.
    xyz = np.array([[2.0, 0.0, 0.0], [4.0, -0.4, 0.0]])
    out = render_overlay(img, xyz, CAM, EXT, radius=0, near=2.0, far=4.0, alpha=1.0)
    near_c, far_c = depth_colours(np.array([2.0, 4.0]), 2.0, 4.0)
    np.testing.assert_array_equal(out[50, 100], near_c)  # pixel (u=99.5 -> 100, v=49.5 -> 50)
    np.testing.assert_array_equal(out[50, 110], far_c)
    assert not np.array_equal(near_c, far_c)
    assert img.sum() == 0  # the input is not drawn on


def test_nearer_point_wins_a_shared_pixel():
    img = np.zeros((100, 200, 3), np.uint8)
    xyz = np.array([[2.0, 0.0, 0.0], [5.0, 0.0, 0.0]])  # same ray, two depths
    for order in (xyz, xyz[::-1]):
        out = render_overlay(img, order, CAM, EXT, radius=0, near=2.0, far=5.0, alpha=1.0)
        np.testing.assert_array_equal(out[50, 100], depth_colours(np.array([2.0]), 2.0, 5.0)[0])


def test_points_behind_or_outside_are_skipped():
    img = np.zeros((100, 200), np.uint8)
    out = render_overlay(img, np.array([[-2.0, 0, 0], [2.0, 50.0, 0]]), CAM, EXT)
    assert out.shape == (100, 200, 3) and out.sum() == 0


def test_accumulator_bounds_memory_and_drops_no_returns():
    acc = CloudAccumulator(max_points=250)
    frame = np.ones((100, 3), np.float32)
    frame[:10] = 0.0  # Livox no-return
    frame[10] = np.nan
    for _ in range(4):
        acc.add(frame)
    assert acc.n_points == 250 and acc.full and acc.frames == 4
    assert acc.dropped["invalid"] == 44 and acc.dropped["over_capacity"] == 4 * 89 - 250
    assert acc.points().shape == (250, 3)


def test_load_cloud_formats(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    np.save(tmp_path / "c.npy", xyz)
    write_pcd(tmp_path / "c.pcd", xyz)
    np.testing.assert_array_equal(load_cloud(tmp_path / "c.npy"), xyz)
    np.testing.assert_array_equal(load_cloud(tmp_path / "c.pcd"), xyz)
    with pytest.raises(CalibInputError, match="no such file"):
        load_cloud(tmp_path / "missing.pcd")
    (tmp_path / "c.ply").write_text("ply")
    with pytest.raises(CalibInputError, match="unknown cloud format"):
        load_cloud(tmp_path / "c.ply")
    np.save(tmp_path / "zeros.npy", np.zeros((5, 3)))
    with pytest.raises(CalibInputError, match="no valid points"):
        load_cloud(tmp_path / "zeros.npy")


def test_lvx_recording_gives_its_points(tmp_path):
    from services.lidar.lvx import LvxDevice, LvxWriter
    from services.lidar.protocol import cartesian_points, encode_packet

    rng = np.random.default_rng(4)
    mm = rng.integers(500, 5000, size=(5, 100, 3))
    mm[0, :7] = 0  # no-returns are dropped
    path = tmp_path / "rec.lvx"
    with LvxWriter(path, [LvxDevice("0TFDFCE00502151")]) as w:
        for k in range(5):
            pts = cartesian_points(mm[k], np.full(100, 30, np.uint8))
            w.write(encode_packet(pts, 10_000_000 * k))
        bad = bytearray(encode_packet(cartesian_points(mm[0], np.full(100, 30, np.uint8)), 60_000_000))
        bad[0] = 9  # a packet of an unknown protocol version: counted, the rest kept
        w.write(bytes(bad))
    xyz, errors = read_lvx_points(path)
    assert errors["bad_version"] == 1
    want = mm.reshape(-1, 3)[7:].astype(np.float32) * np.float32(1e-3)
    np.testing.assert_allclose(xyz, want, rtol=0, atol=1e-6)
    np.testing.assert_allclose(load_cloud(path), want, atol=1e-6)
    (tmp_path / "bad.lvx").write_bytes(b"not an lvx file at all, sorry")
    with pytest.raises(CalibInputError, match="not a usable .lvx"):
        load_cloud(tmp_path / "bad.lvx")
