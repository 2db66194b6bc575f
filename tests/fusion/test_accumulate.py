"""Accumulating clouds over frames: still platform, odometry, resets, and the gain in precision."""

import numpy as np
import pytest

from services.fusion import synthetic as sy
from services.fusion.calib_io import rotation_from_rpy
from services.fusion.core import CloudAccumulator, Fuser, FusionConfig, FusionInputError

MS = 1_000_000


def pose(x, y, yaw):
    T = np.eye(4)
    T[:3, :3] = rotation_from_rpy(0.0, 0.0, yaw)
    T[:3, 3] = [x, y, 0.0]
    return T


def test_still_platform_concatenates_the_last_n():
    acc = CloudAccumulator(max_frames=3)
    clouds = [np.full((4, 3), k, np.float32) for k in range(5)]
    for k, c in enumerate(clouds):
        merged = acc.add(c, k * 100 * MS)
    assert len(acc) == 3
    np.testing.assert_array_equal(np.unique(merged[:, 0]), [2, 3, 4])


def test_odometry_moves_old_points_into_the_current_frame():
    """World points seen from three poses land on the same place in the newest LiDAR frame."""
    rng = np.random.default_rng(0)
    world = rng.uniform([1, -1, -0.5], [3, 1, 0.5], (50, 3))
    poses = [pose(0.0, 0.0, 0.0), pose(0.1, 0.02, 0.03), pose(0.25, 0.05, -0.02)]
    acc = CloudAccumulator(max_frames=5)
    for k, T in enumerate(poses):
        inv = np.linalg.inv(T)
        local = world @ inv[:3, :3].T + inv[:3, 3]  # what the LiDAR sees at pose T
        merged = acc.add(local, k * 100 * MS, pose=T)
    inv_now = np.linalg.inv(poses[-1])
    expect = world @ inv_now[:3, :3].T + inv_now[:3, 3]
    for k in range(3):
        np.testing.assert_allclose(merged[50 * k:50 * (k + 1)], expect, atol=1e-9)


def test_motion_without_pose_mixed_poses_old_frames_and_time_going_back_reset():
    acc = CloudAccumulator(max_frames=10, max_age_ns=250 * MS)
    pts = np.zeros((2, 3))
    acc.add(pts, 0)
    acc.add(pts, 100 * MS)
    assert len(acc) == 2
    acc.add(pts, 200 * MS, still=False)  # moving and no odometry: only this frame is valid
    assert len(acc) == 1 and acc.resets == 1
    acc.add(pts, 300 * MS)
    acc.add(pts, 400 * MS, pose=np.eye(4))  # poses start: earlier frames have none
    assert len(acc) == 1 and acc.resets == 2
    for t in (500, 600, 700):
        acc.add(pts, t * MS, pose=np.eye(4))
    assert len(acc) == 3  # 450 ms and older are past max_age
    acc.add(pts, 100 * MS, pose=np.eye(4))  # a stamp from the past: start again
    assert len(acc) == 1


@pytest.mark.parametrize("bad", [np.eye(3), np.full((4, 4), np.nan), np.diag([2.0, 1, 1, 1])])
def test_bad_pose_is_a_named_error(bad):
    with pytest.raises(FusionInputError, match="pose"):
        CloudAccumulator().add(np.zeros((1, 3)), 0, pose=bad)


def test_accumulating_ten_frames_tightens_the_estimate():
    cam, ext = sy.paper_camera(), sy.rig_extrinsic(0.08)
    tg = sy.ranging_target([1.6, 0.05, -0.04], 0.075, cam, ext)
    scene = sy.Scene([tg.sphere], [sy.Plane(np.array([2.6, 0, 0]), np.array([1.0, 0, 0]))])
    errs = {1: [], 10: []}
    for n in (1, 10):
        rng = np.random.default_rng(1)
        fuser = Fuser(cam, ext, FusionConfig(), accumulate_frames=n)
        for k in range(40):
            merged = fuser.add_cloud(sy.scan(scene, rng, n=10_000), k * 100 * MS)
            if k >= 10:
                res = fuser.fuse(merged, tg.box[None])
                errs[n].append(res.position_lidar[0] - tg.truth_lidar)
    rms = {n: np.sqrt(np.mean(np.square(e), axis=0)) for n, e in errs.items()}
    assert rms[10][0] < rms[1][0] / 2  # sqrt(10) in theory; the window overlaps between frames


def test_a_late_frame_is_fused_alone_and_the_history_stays_for_the_next():
    acc = CloudAccumulator(max_frames=5, max_age_ns=1_100 * MS)
    one = np.ones((10, 3))
    for t in (1000, 1100, 1200, 1300):
        merged = acc.add(one, t * MS)
    assert len(merged) == 40
    late = acc.add(2 * one, 900 * MS)  # a frame that came after newer ones
    assert len(late) == 10 and np.all(late == 2) and acc.late == 1 and acc.resets == 0
    assert len(acc.add(one, 1400 * MS)) == 50  # the four before it and this one, the late one left out
