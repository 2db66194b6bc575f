"""Odometry: pose interpolation, deskewing a cloud measured on the move, and the service
accumulating clouds while the robot drives."""

import numpy as np
import pytest

from services.fusion import synthetic as sy
from services.fusion.odometry import PoseBuffer, PoseUnavailable, deskew
from services.sim.geometry import rot_z
from shared import keys
from shared.schemas import Header, Odometry
from shared.transforms import matrix_to_quat, quat_to_matrix
from tests.fusion.test_service import CAM, EXT, T0, dets_msg, fake_service, frame_msg

MS = 1_000_000
V = np.array([0.5, 0.05, 0.0])  # m/s, LiDAR-frame axes at t = 0
YAW_RATE = 0.4  # rad/s: a robot turning, so rotation matters too


def true_pose(t_ns, t_ref_ns=0):
    """T_world_lidar at t: a constant-rate turn with a constant velocity (world = LiDAR at t_ref)."""
    dt = (t_ns - t_ref_ns) * 1e-9
    return rot_z(YAW_RATE * dt), V * dt


def filled(buffer, t0_ns, t1_ns, step_ns=20 * MS, t_ref_ns=0):
    for t in range(t0_ns, t1_ns + 1, step_ns):
        R, p = true_pose(t, t_ref_ns)
        buffer.add(t, p, matrix_to_quat(R))
    return buffer


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_matrix(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        q2 = matrix_to_quat(R)
        assert np.allclose(q2, q, atol=1e-9) or np.allclose(q2, -q, atol=1e-9)


def test_poses_between_samples_follow_the_motion():
    b = filled(PoseBuffer(), -500 * MS, 500 * MS)
    ts = np.array([-437, -3, 0, 11, 250, 499]) * MS
    R, p = b.poses_at(ts)
    for k, t in enumerate(ts):
        Rt, pt = true_pose(t)
        np.testing.assert_allclose(p[k], pt, atol=1e-9)  # linear motion: interpolation is exact
        np.testing.assert_allclose(R[k], Rt, atol=1e-6)  # nlerp of a 8 mrad step: ~1e-7


def test_outside_the_samples_is_refused_by_name_and_a_little_past_the_end_extrapolates():
    b = filled(PoseBuffer(max_extrapolate_ns=60 * MS), 0, 400 * MS)
    with pytest.raises(PoseUnavailable, match=str(-100 * MS)):
        b.pose_at(-100 * MS)
    with pytest.raises(PoseUnavailable, match="samples cover 0 .. 400000000"):
        b.pose_at(480 * MS)
    np.testing.assert_allclose(b.pose_at(440 * MS)[:3, 3], true_pose(440 * MS)[1], atol=1e-9)
    with pytest.raises(PoseUnavailable, match="no samples"):
        PoseBuffer().pose_at(0)


def test_out_of_order_samples_are_sorted_and_old_ones_leave_the_horizon():
    b = PoseBuffer(horizon_ns=1000 * MS)
    for t in (200, 0, 100, 900, 1500, 700, 300):
        R, p = true_pose(t * MS)
        b.add(t * MS, p, matrix_to_quat(R))
    assert b.span() == (700 * MS, 1500 * MS)  # 0 .. 300 are more than 1 s older than 1500
    assert len(b) == 3
    np.testing.assert_allclose(b.pose_at(800 * MS)[:3, 3], true_pose(800 * MS)[1], atol=1e-9)


def test_a_late_sample_is_dropped_but_a_clock_that_went_back_restarts_the_buffer():
    b = filled(PoseBuffer(horizon_ns=1000 * MS, restart_after=3), 5000 * MS, 6000 * MS)
    late = true_pose(100 * MS)
    b.add(100 * MS, late[1], matrix_to_quat(late[0]))  # one sample 5 s late: dropped
    assert (b.stale, b.resets, b.span()) == (1, 0, (5000 * MS, 6000 * MS))
    R, p = true_pose(6020 * MS)
    b.add(6020 * MS, p, matrix_to_quat(R))  # fresh: the run ends
    filled(b, 0, 40 * MS)  # three in a row from a clock restarted at 0
    assert (b.stale, b.resets, b.span(), len(b)) == (4, 1, (0, 40 * MS), 3)
    filled(b, 60 * MS, 200 * MS)  # and the odometry goes on in the new timeline
    np.testing.assert_allclose(b.pose_at(150 * MS)[:3, 3], true_pose(150 * MS)[1], atol=1e-9)


def test_a_jump_between_two_samples_has_no_pose_inside_it():
    """The simulator starting its row over (8 m back in one 20 ms step): interpolating would put
    the instants between the samples anywhere on those 8 m."""
    b = PoseBuffer()
    for k in range(11):  # 0 .. 200 ms at 0.5 m/s, then from 220 ms on 8 m back
        t = k * 20 * MS
        b.add(t, [0.5 * t * 1e-9, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
    b.add(220 * MS, [0.5 * 0.22 - 8.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
    b.add(240 * MS, [0.5 * 0.24 - 8.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(b.pose_at(190 * MS)[:3, 3], [0.095, 0, 0], atol=1e-12)  # before it: motion
    np.testing.assert_allclose(b.pose_at(200 * MS)[:3, 3], [0.1, 0, 0], atol=1e-12)  # its ends: samples
    np.testing.assert_allclose(b.pose_at(230 * MS)[:3, 3], [0.115 - 8.0, 0, 0], atol=1e-12)
    with pytest.raises(PoseUnavailable, match=r"jumps 7.99 m between its samples at 200000000 and 220000000 ns"):
        b.pose_at(210 * MS)
    pts = np.ones((3, 3))
    deskew(pts, np.array([180, 200, 200]) * MS, b, 190 * MS)  # up to the jump's first sample: fine
    with pytest.raises(PoseUnavailable, match="jumps"):
        deskew(pts, np.array([180, 205, 225]) * MS, b, 190 * MS)
    # the jump between the points and the reference instant (the image came after the frame's last
    # return): every point would be moved 8 m
    with pytest.raises(PoseUnavailable, match=r"no odometry at 230000000 ns \(the odometry jumps 7.99 m"):
        deskew(pts, np.array([160, 180, 190]) * MS, b, 230 * MS)
    with pytest.raises(PoseUnavailable, match="jumps 7.99 m"):  # and before them
        deskew(pts, np.array([225, 230, 240]) * MS, b, 190 * MS)
    assert b.first_jump(150 * MS, 190 * MS) is None and b.first_jump(230 * MS, 150 * MS) == 10
    # a turn of 0.5 rad in 20 ms (25 rad/s) is a jump too; 0.04 rad (2 rad/s) is not
    r = PoseBuffer()
    for t, a in ((0, 0.0), (20 * MS, 0.04), (40 * MS, 0.54)):
        r.add(t, [0.0, 0.0, 0.0], matrix_to_quat(rot_z(a)))
    np.testing.assert_allclose(r.pose_at(10 * MS)[:3, :3], rot_z(0.02), atol=1e-9)
    with pytest.raises(PoseUnavailable, match="rad/s"):
        r.pose_at(30 * MS)
    with pytest.raises(PoseUnavailable, match="jumps"):  # nor extrapolated along it
        r.pose_at(50 * MS)


def test_deskew_keeps_nan_points_to_themselves_and_one_sample_holds_the_pose():
    b = filled(PoseBuffer(), -100 * MS, 100 * MS)
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [2.0, 0.0, 1.0]])
    ts = np.array([-20, 0, 20]) * MS
    out = deskew(pts, ts, b, 0)
    assert np.isnan(out[1]).all() and np.isfinite(out[[0, 2]]).all()
    np.testing.assert_allclose(out[[0, 2]], deskew(pts[[0, 2]], ts[[0, 2]], b, 0), atol=1e-12)
    one = PoseBuffer()
    one.add(0, [1.0, 2.0, 0.0], matrix_to_quat(rot_z(0.5)))
    np.testing.assert_array_equal(deskew(pts[[0, 2]], ts[[0, 2]], one, 10 * MS), pts[[0, 2]])
    assert deskew(np.zeros((0, 3)), np.zeros(0, np.int64), one, 0).shape == (0, 3)


def test_deskew_puts_points_measured_on_the_move_where_they_are_at_the_reference_instant():
    rng = np.random.default_rng(1)
    world = rng.uniform([1.0, -1.0, -0.5], [3.0, 1.0, 0.5], (6000, 3))
    ts = np.sort(rng.integers(-25 * MS, 25 * MS, len(world)))
    local = np.empty_like(world)
    for i, t in enumerate(ts):  # the test's own per-point reference, a loop on purpose
        R, p = true_pose(t)
        local[i] = R.T @ (world[i] - p)
    b = filled(PoseBuffer(), -100 * MS, 100 * MS)
    R0, p0 = true_pose(10 * MS)
    expected = (world - p0) @ R0  # R0^T (w - p0), row form
    out = deskew(local, ts, b, 10 * MS)
    assert np.abs(out - expected).max() < 1e-6
    assert np.abs(local - expected).max() > 0.01  # without it the cloud is smeared by centimetres
    perm = rng.permutation(len(ts))
    np.testing.assert_allclose(deskew(local[perm], ts[perm], b, 10 * MS), out[perm], atol=1e-12)
    with pytest.raises(PoseUnavailable, match="extrapolated 60 ms either side"):
        deskew(local, ts + 400 * MS, b, 10 * MS)
    with pytest.raises(ValueError, match=r"points must be \(N, 3\), got shape \(6000, 2\)"):
        deskew(local[:, :2], ts, b, 10 * MS)
    with pytest.raises(ValueError, match="6000 points but t_ns has shape"):
        deskew(local, ts[:-1], b, 10 * MS)


def test_odometry_of_the_base_is_moved_to_the_lidar_by_the_mount():
    T_bl = np.eye(4)
    T_bl[:3, :3], T_bl[:3, 3] = rot_z(0.3), [0.4, -0.1, 0.8]
    b = PoseBuffer(lidar_in_child=T_bl)
    T_ob = np.eye(4)
    T_ob[:3, :3], T_ob[:3, 3] = rot_z(1.1), [5.0, 2.0, 0.0]
    b.add(0, T_ob[:3, 3], matrix_to_quat(T_ob[:3, :3]))
    np.testing.assert_allclose(b.pose_at(0), T_ob @ T_bl, atol=1e-12)


# --- the service: a robot driving towards three heads ---------------------------------------------

T_REF = 400 * MS  # the last frame's instant; the world is the LiDAR frame then


def moving_frames(targets, scene, rng, fids=range(5)):
    """Frames 0..4 at 10 Hz, each 50 ms of points measured from where the LiDAR was at each instant."""
    frames = []
    for fid in fids:
        t_img = fid * 100 * MS
        pts, offs = [], []
        for slot in range(10):  # 5 ms slots: one origin each (the scene's raycaster takes one)
            t = t_img - 25 * MS + slot * 5 * MS
            R, p = true_pose(t, T_REF)
            u = sy.scan_directions(600, rng)
            r = sy.raycast(scene, u @ R.T, origin=p)
            ok = np.isfinite(r) & (r < 50)
            pts.append(u[ok] * (r[ok] + rng.normal(0, 0.02, ok.sum()))[:, None])
            offs.append(np.full(ok.sum(), slot * 5 * MS))
        msg = frame_msg(fid, np.concatenate(pts))
        msg.cloud.header.stamp_ns = T0 + t_img - 25 * MS
        msg.cloud.t_offset_ns = np.concatenate(offs).astype(np.uint32)
        msg.cloud.header.frame_id = "livox_frame"
        frames.append(msg)
    return frames


def odometry_msgs(t0_ns, t1_ns):
    out = []
    for k, t in enumerate(range(t0_ns, t1_ns + 1, 20 * MS)):
        R, p = true_pose(t, T_REF)
        out.append(Odometry(header=Header(stamp_ns=T0 + t, frame_id="odom", seq=k), child_frame_id="livox_frame",
                            position=tuple(p), orientation=tuple(matrix_to_quat(R)), linear=tuple(V)))
    return out


def test_service_accumulates_while_driving_only_with_odometry(calib):
    rng = np.random.default_rng(4)
    targets = [sy.ranging_target([1.3 + 0.2 * i, -0.3 + 0.3 * i, 0.05], 0.07, CAM, EXT, i) for i in range(3)]
    scene = sy.Scene([t.sphere for t in targets], [sy.Plane(np.array([0, 0, -0.3]), np.array([0, 0, 1.0]))])
    frames = moving_frames(targets, scene, rng)
    err, sig = {}, {}
    for case in ("odometry", "still"):
        bus, svc = fake_service(calib, accumulate_frames=5, odometry=case == "odometry")
        if case == "odometry":
            for m in odometry_msgs(-100 * MS, 500 * MS):
                bus.put(keys.odometry("r1"), m)
        for f in frames:
            bus.put(keys.frame("r1", "c0"), f)
        bus.put(keys.detections("r1", "c0"), dets_msg(4, [t.box for t in targets]))
        (msg,) = bus.published[keys.objects("r1", "c0")]
        assert all(o.status == "ok" for o in msg.objects)
        err[case] = np.array([np.linalg.norm(np.array(o.position_lidar) - t.truth_lidar)
                              for o, t in zip(msg.objects, targets)])
        sig[case] = np.array([o.sigma_m for o in msg.objects])
        if case == "odometry":
            c = svc.stats.counters()
            assert c["odometry.poses"] == 31 and "odometry.missing" not in c
    # five frames of 2 cm noise moved exactly: errors within their own sigma (~2.5 mm)
    assert np.all(err["odometry"] < 4 * sig["odometry"]) and err["odometry"].mean() < 0.005, (err, sig)
    # taken as still, 0.2 m of driving smears the heads: worse, and more scattered
    assert err["still"].max() > 3 * err["odometry"].mean() and np.all(sig["still"] > sig["odometry"]), (err, sig)


def test_service_fuses_a_frame_the_odometry_misses_alone_and_counts_it(calib):
    rng = np.random.default_rng(5)
    targets = [sy.ranging_target([1.5, 0.0, 0.05], 0.07, CAM, EXT, 0)]
    scene = sy.Scene([t.sphere for t in targets], [])
    bus, svc = fake_service(calib, accumulate_frames=5, odometry=True)
    bus.put(keys.odometry("r1"), odometry_msgs(0, 0)[0].model_copy(update={"child_frame_id": "base_link"}))
    other_parent = odometry_msgs(0, 0)[0]
    other_parent.header.frame_id = "map"  # another source's frame: its poses cannot be mixed in
    bus.put(keys.odometry("r1"), other_parent)
    for m in odometry_msgs(-100 * MS, 200 * MS):  # covers frames 0-2 only
        bus.put(keys.odometry("r1"), m)
    for f in moving_frames(targets, scene, rng):
        bus.put(keys.frame("r1", "c0"), f)
    bus.put(keys.detections("r1", "c0"), dets_msg(4, [t.box for t in targets]))
    (msg,) = bus.published[keys.objects("r1", "c0")]
    assert msg.objects[0].status == "ok"
    c = svc.stats.counters()
    assert c["odometry.rejected"] == 2 and c["odometry.missing"] == 2  # frames 3 and 4
    assert np.linalg.norm(np.array(msg.objects[0].position_lidar) - targets[0].truth_lidar) < 0.03


def test_service_follows_an_odometry_whose_clock_went_back(calib):
    """Odometry of an earlier run stamped 100 s ahead (the controller restarted since): the samples
    of the new timeline are not all dropped as older than the buffer; the frames are deskewed."""
    rng = np.random.default_rng(6)
    targets = [sy.ranging_target([1.5, 0.0, 0.05], 0.07, CAM, EXT, 0)]
    scene = sy.Scene([t.sphere for t in targets], [])
    bus, svc = fake_service(calib, accumulate_frames=5, odometry=True)
    for m in odometry_msgs(100_000 * MS, 100_100 * MS):
        bus.put(keys.odometry("r1"), m)
    for m in odometry_msgs(-100 * MS, 500 * MS):
        bus.put(keys.odometry("r1"), m)
    for f in moving_frames(targets, scene, rng):
        bus.put(keys.frame("r1", "c0"), f)
    bus.put(keys.detections("r1", "c0"), dets_msg(4, [t.box for t in targets]))
    (msg,) = bus.published[keys.objects("r1", "c0")]
    c = svc.stats.counters()
    assert c["odometry.resets"] == 1 and c["odometry.stale"] == 5 and "odometry.missing" not in c, c
    assert c["odometry.poses"] == 6 + 31
    assert msg.objects[0].status == "ok"
    assert np.linalg.norm(np.array(msg.objects[0].position_lidar) - targets[0].truth_lidar) < 0.01


def test_a_dropout_in_the_odometry_has_no_pose_inside_it():
    """A 600 ms gap between samples: the robot may have turned and come back, so instants in it are
    refused by name instead of interpolated along a straight line; the samples themselves hold."""
    b = PoseBuffer(max_gap_ns=250 * MS)
    for t in (0, 20, 40, 640, 660):
        R, p = true_pose(t * MS)
        b.add(t * MS, p, matrix_to_quat(R))
    np.testing.assert_allclose(b.pose_at(30 * MS)[:3, 3], true_pose(30 * MS)[1], atol=1e-9)
    np.testing.assert_allclose(b.pose_at(640 * MS)[:3, 3], true_pose(640 * MS)[1], atol=1e-9)
    with pytest.raises(PoseUnavailable, match="600 ms gap"):
        b.pose_at(300 * MS)
    with pytest.raises(PoseUnavailable, match="gap"):
        deskew(np.ones((3, 3)), np.array([30, 300, 650]) * MS, b, 650 * MS)


def test_clouds_on_both_sides_of_an_odometry_jump_are_not_merged(calib):
    """The odometry relocalises 0.2 m between frames 2 and 3, where no point of either was measured:
    moved by those poses, frames 0-2 would land 0.2 m in front of the heads as ghosts."""
    rng = np.random.default_rng(7)
    targets = [sy.ranging_target([1.3 + 0.2 * i, -0.3 + 0.3 * i, 0.05], 0.07, CAM, EXT, i) for i in range(3)]
    scene = sy.Scene([t.sphere for t in targets], [sy.Plane(np.array([0, 0, -0.3]), np.array([0, 0, 1.0]))])
    frames = moving_frames(targets, scene, rng)
    bus, svc = fake_service(calib, accumulate_frames=5, odometry=True)
    for m in odometry_msgs(-100 * MS, 500 * MS):
        if m.header.stamp_ns - T0 >= 250 * MS:  # the relocalised odometry, 0.2 m further on
            m = m.model_copy(update={"position": tuple(np.array(m.position) + [0.2, 0.0, 0.0])})
        bus.put(keys.odometry("r1"), m)
    for f in frames:
        bus.put(keys.frame("r1", "c0"), f)
    bus.put(keys.detections("r1", "c0"), dets_msg(4, [t.box for t in targets]))
    (msg,) = bus.published[keys.objects("r1", "c0")]
    err = [np.linalg.norm(np.array(o.position_lidar) - t.truth_lidar) for o, t in zip(msg.objects, targets)]
    assert all(o.status == "ok" for o in msg.objects) and max(err) < 0.01, err
    assert svc.stats.counters()["odometry.discontinuous"] == 1


def test_a_frame_published_twice_is_accumulated_once(calib):
    rng = np.random.default_rng(8)
    targets = [sy.ranging_target([1.5, 0.0, 0.05], 0.07, CAM, EXT, 0)]
    scene = sy.Scene([t.sphere for t in targets], [])
    frames = moving_frames(targets, scene, rng, fids=(3, 4))
    n_points = []
    for copies in (1, 4):
        bus, svc = fake_service(calib, accumulate_frames=5, odometry=True, estimator="median")
        for m in odometry_msgs(200 * MS, 500 * MS):
            bus.put(keys.odometry("r1"), m)
        for _ in range(copies):
            bus.put(keys.frame("r1", "c0"), frames[0])
        bus.put(keys.frame("r1", "c0"), frames[1])
        bus.put(keys.detections("r1", "c0"), dets_msg(4, [t.box for t in targets]))
        (msg,) = bus.published[keys.objects("r1", "c0")]
        assert msg.objects[0].status == "ok"
        n_points.append(msg.objects[0].n_points)
    assert n_points[0] == n_points[1], n_points
    assert svc.stats.counters()["frames_duplicate"] == 3


def test_the_cloud_is_deskewed_to_the_image_instant_sync_gives(calib):
    """With a camera offset, the image's instant on the LiDAR's clock is not its stamp: sync says
    which (SyncedFrame.instant_ns), and the position is the heads' at that instant."""
    rng = np.random.default_rng(9)
    targets = [sy.ranging_target([1.5, 0.0, 0.05], 0.07, CAM, EXT, 0)]
    scene = sy.Scene([t.sphere for t in targets], [])
    (frame,) = moving_frames(targets, scene, rng, fids=[4])
    offset = -40 * MS  # the camera's stamps run 40 ms late on the LiDAR's clock
    frame.header.stamp_ns -= offset  # the image's own stamp ...
    frame.instant_ns = T0 + 400 * MS  # ... and where sync put it on the LiDAR's clock
    frame.image.header.stamp_ns = frame.header.stamp_ns
    bus, _svc = fake_service(calib, odometry=True)
    for m in odometry_msgs(-100 * MS, 500 * MS):
        bus.put(keys.odometry("r1"), m)
    bus.put(keys.frame("r1", "c0"), frame)
    bus.put(keys.detections("r1", "c0"), dets_msg(4, [t.box for t in targets]))
    (msg,) = bus.published[keys.objects("r1", "c0")]
    assert msg.objects[0].status == "ok"
    # at 0.5 m/s, deskewing to the stamp instead would put the head 20 mm further on
    assert np.linalg.norm(np.array(msg.objects[0].position_lidar) - targets[0].truth_lidar) < 0.008


def test_extrapolation_runs_along_samples_far_enough_apart():
    """Samples at 0, 20, 40 and 41 ms, the last 0.5 mm off: along the last two alone, 60 ms ahead
    would be 30 mm off; along 20 ms of base it stays within a millimetre or two."""
    b = PoseBuffer()
    q = matrix_to_quat(np.eye(3))
    for t_ms, noise in ((0, 0.0), (20, 0.0), (40, 0.0), (41, 0.0005)):
        b.add(t_ms * MS, [0.5 * t_ms / 1000 + noise, 0.0, 0.0], q)
    x = b.pose_at(100 * MS)[0, 3]
    assert abs(x - 0.050) < 0.002, x
    x_before = b.pose_at(-50 * MS)[0, 3]
    assert abs(x_before + 0.025) < 1e-9, x_before  # before the first: along 0 -> 20 ms
    # deskew extrapolates the same way: a point measured at 100 ms, referred to 41 ms
    p = deskew(np.zeros((1, 3)), np.array([100 * MS]), b, 41 * MS)
    np.testing.assert_allclose(p[0], [x - b.pose_at(41 * MS)[0, 3], 0.0, 0.0], atol=1e-9)
