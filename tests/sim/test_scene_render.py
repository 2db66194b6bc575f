"""Determinism, truth boxes against the id buffer, camera/LiDAR agreement, truth across frames."""

import numpy as np
import pytest

from services.sim.config import CameraEffects
from services.sim.render import CameraRenderer
from services.sim.scene import STAGES, build_scene, stage_name
from services.sim.sim import FieldSim

from .conftest import small_config


def test_same_seed_same_scene_and_image_other_seed_other_scene():
    a, b, c = (build_scene(small_config(seed=s, length_m=3.0)) for s in (5, 5, 6))
    np.testing.assert_array_equal(a.ell.centre, b.ell.centre)
    np.testing.assert_array_equal(a.texture, b.texture)
    np.testing.assert_array_equal(a.hf.z, b.hf.z)
    K = a.config.rig.intrinsics.scaled(0.25)
    fa = CameraRenderer(a, K).render(0.7)
    fb = CameraRenderer(b, K).render(0.7)
    np.testing.assert_array_equal(fa.bgr, fb.bgr)
    assert [x.xyxy for x in fa.boxes] == [x.xyxy for x in fb.boxes]
    assert a.ell.centre.shape != c.ell.centre.shape or not np.allclose(a.ell.centre, c.ell.centre)
    fc = CameraRenderer(c, K).render(0.7)
    assert np.abs(fa.bgr.astype(int) - fc.bgr.astype(int)).mean() > 5


def test_changing_weeds_leaves_the_crop_alone():
    a = build_scene(small_config(seed=5, length_m=3.0, weeds_per_m2=2.0))
    b = build_scene(small_config(seed=5, length_m=3.0, weeds_per_m2=12.0))
    np.testing.assert_array_equal(np.array([p.base for p in a.plants]), np.array([p.base for p in b.plants]))
    assert (b.owner_kind == 1).sum() > (a.owner_kind == 1).sum()


def test_stage_names_and_growth():
    assert [stage_name(s) for s in (0.0, 0.2, 0.5, 0.9)] == list(STAGES)
    young = build_scene(small_config(stage=0.05, stage_spread=0.0, length_m=3.0))
    old = build_scene(small_config(stage=0.95, stage_spread=0.0, length_m=3.0))
    assert max(p.radius_m for p in young.plants) < 0.08
    assert min(p.radius_m for p in old.plants) > 0.25
    assert not any(p.has_head for p in young.plants) and all(p.has_head for p in old.plants)
    # Harvest-size plants at 0.45 m spacing overlap their neighbours.
    assert 2 * min(p.radius_m for p in old.plants) > old.config.field.in_row_spacing_m


def test_boxes_cover_every_pixel_of_their_plant_and_are_tight(small_sim):
    f = small_sim.render(0.5)
    sc = small_sim.scene
    assert len(f.boxes) >= 8
    ids = f.ids.astype(np.int64) - 1
    seen_cabbages = set(np.unique(ids[ids >= 0])) & set(np.nonzero(sc.owner_kind == 0)[0])
    boxed = {int(np.nonzero(sc.owner_plant == b.plant)[0][0]) for b in f.boxes}
    assert seen_cabbages <= boxed, "a plant with pixels in the image has no box"
    for b in f.boxes:
        o = int(np.nonzero(sc.owner_plant == b.plant)[0][0])
        vv, uu = np.nonzero(ids == o)
        assert len(vv) == b.visible_px
        x0, y0, x1, y1 = b.xyxy
        assert uu.min() >= np.floor(x0) - 1 and uu.max() <= np.ceil(x1) + 1
        assert vv.min() >= np.floor(y0) - 1 and vv.max() <= np.ceil(y1) + 1
        if b.occluded < 0.01 and b.truncated == 0 and len(vv) > 500:
            # Nothing in front of it: the pixels reach the box on every side.
            assert abs(uu.min() - x0) <= 2 and abs(uu.max() - x1) <= 2
            assert abs(vv.min() - y0) <= 2 and abs(vv.max() - y1) <= 2
        assert 0.0 <= b.occluded <= 1.0 and b.visible_px <= b.amodal_px


def test_truth_boxes_without_colour_match_the_render(small_sim):
    f = small_sim.render(0.8)
    boxes = small_sim.renderer.truth_boxes(0.8)
    assert [(b.plant, b.visible_px) for b in boxes] == [(b.plant, b.visible_px) for b in f.boxes]


def test_plants_look_different_from_soil(small_sim):
    f = small_sim.renderer.render(0.5, effects=CameraEffects(noise_sigma=0.0))
    g = f.bgr[..., 1].astype(float) - f.bgr[..., 2].astype(float)  # green minus red
    plant = f.ids > 0
    assert plant.mean() > 0.1
    assert np.median(g[plant]) > np.median(g[~plant]) + 20


def test_lidar_hits_on_a_plant_land_on_that_plant_in_the_image(small_sim):
    """Both sensors see one scene: project LiDAR hits into the camera and read the id buffer."""
    from services.lidar.virtual import rosette_directions

    t = 0.5
    f = small_sim.render(t)
    dirs = rosette_directions(np.arange(20000) * 1e-5)
    hits = small_sim.cast_lidar(dirs, t)  # all at the frame's instant
    p_l = dirs * hits.t[:, None]
    p_c = small_sim.extrinsic.apply(p_l)
    K = small_sim.renderer.K
    on_plant = (hits.owner >= 0) & np.isfinite(hits.t)
    u = np.round(K.fx * p_c[:, 0] / p_c[:, 2] + K.cx).astype(int)
    v = np.round(K.fy * p_c[:, 1] / p_c[:, 2] + K.cy).astype(int)
    inside = on_plant & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    assert inside.sum() > 2000
    same = f.ids[v[inside], u[inside]].astype(int) - 1 == hits.owner[inside]
    # The 7 cm baseline hides a few LiDAR-visible leaf edges from the camera; nearly all agree.
    assert same.mean() > 0.9


def test_truth_is_consistent_across_frames_and_frames(small_sim):
    sim = small_sim
    t1, t2 = 0.3, 0.9
    a, b = sim.truth(t1), sim.truth(t2)
    E = sim.extrinsic
    for x in (a, b):
        for p in x[:20]:
            np.testing.assert_allclose(p["head_cam"], E.R @ np.array(p["head_lidar"]) + E.t, atol=1e-9)
            np.testing.assert_allclose(p["top_cam"], E.R @ np.array(p["top_lidar"]) + E.t, atol=1e-9)
    # Field positions stay; sensor-frame positions move by the robot's travel, seen in the LiDAR frame.
    shift = sim.kin.R_world_lidar.T @ (sim.kin.velocity() * (t2 - t1))
    for p, q in zip(a, b):
        assert p["position_field"] == q["position_field"]
        np.testing.assert_allclose(np.array(q["head_lidar"]) - np.array(p["head_lidar"]), -shift, atol=1e-9)


def test_truth_top_is_hit_by_a_lidar_ray_aimed_at_it(small_sim):
    sim = small_sim
    truth = sim.truth(0.5)
    near = [(i, p) for i, p in enumerate(truth) if 0.8 < np.linalg.norm(p["top_lidar"]) < 2.5]
    assert len(near) >= 4
    on_top = 0
    for i, p in near[:10]:
        top = np.array(p["top_lidar"])
        h = sim.cast_lidar((top / np.linalg.norm(top))[None], 0.5)
        # The ray meets the surface at or before the plant's top (a neighbour's leaf may be in front)...
        assert h.t[0] <= np.linalg.norm(top) + 1e-6
        # ...and where nothing is in front, it meets this plant at the top itself.
        owner = int(h.owner[0])
        if owner >= 0 and sim.scene.owner_plant[owner] == i and abs(h.t[0] - np.linalg.norm(top)) < 1e-6:
            on_top += 1
    assert on_top >= len(near[:10]) // 2


def test_truth_top_is_the_highest_point_of_the_plant(small_sim):
    """Rays straight down on a 2 mm grid over each plant: the highest hit on the plant is its top."""
    from services.sim.sim import cast_world

    sc = small_sim.scene
    checked = 0
    for i, p in enumerate(sc.plants[:8]):
        r = p.radius_m * 1.3
        g = np.arange(-r, r, 0.002)
        gx, gy = np.meshgrid(g + p.top[0], g + p.top[1])
        origins = np.stack((gx.ravel(), gy.ravel(), np.full(gx.size, p.top[2] + 0.5)), 1)
        dirs = np.broadcast_to(np.array([0.0, 0.0, -1.0]), origins.shape)
        h = cast_world(sc, origins, dirs)
        mine = (h.owner >= 0) & (sc.owner_plant[np.maximum(h.owner, 0)] == i)
        if not mine.any():
            continue
        z = origins[mine, 2] - h.t[mine]
        assert z.max() <= p.top[2] + 1e-6, f"plant {i}: a point {1000 * (z.max() - p.top[2]):.1f} mm above its top"
        if z.max() > p.top[2] - 0.002:  # the top itself is not under a neighbour's leaf
            checked += 1
    assert checked >= 5


def test_the_box_contains_the_projected_head_when_the_plant_is_in_full_view(small_sim):
    f = small_sim.render(0.5)
    by = {b.plant: b for b in f.boxes}
    truth = small_sim.truth(0.5, f.boxes)
    K = small_sim.renderer.K
    checked = 0
    for p in truth:
        b = by.get(p["id"])
        if b is None or b.truncated > 0:
            continue
        x, y, z = p["head_cam"]
        u, v = K.fx * x / z + K.cx, K.fy * y / z + K.cy
        x0, y0, x1, y1 = p["box"]
        assert x0 - 1 <= u <= x1 + 1 and y0 - 1 <= v <= y1 + 1
        checked += 1
    assert checked >= 3


def test_motion_blur_follows_speed_and_exposure(small_sim):
    r = small_sim.renderer
    pose = small_sim.kin.camera_pose(0.5)
    ground = pose.origin + 1.5 * pose.R[:, 2]
    ground[2] = 0.0
    short = np.hypot(*r.motion_blur_px(pose, ground, 2.0))
    long = np.hypot(*r.motion_blur_px(pose, ground, 8.0))
    assert 0 < short < long and long == pytest.approx(4 * short, rel=0.05)


def test_scene_time_follows_host_time_and_wraps_at_the_field_end():
    sim = FieldSim(small_config(length_m=6.0), start_ns=1_000_000_000)
    assert sim.scene_time(3_000_000_000) == pytest.approx(2.0)
    x = sim.kin.robot_xy(np.array([0.0, 1.0, 1.0 + sim.kin.travel_m / 0.5]))[:, 0]
    assert x[1] - x[0] == pytest.approx(0.5)
    assert x[2] == pytest.approx(x[1])


def test_parts_outside_the_image_are_left_out_without_changing_a_pixel(small_sim):
    """The renderer skips the parts whose drawing cannot reach the image (about half of those of the
    plants in view): drawing every part instead gives the same image, id buffer and boxes."""
    K = small_sim.config.rig.intrinsics.scaled(0.25)
    culled, every = CameraRenderer(small_sim.scene, K), CameraRenderer(small_sim.scene, K)
    every.EDGE_MARGIN_PX = 10**6
    for t in (0.3, 1.1, 2.4):
        _, uv = culled._outlines(small_sim.kin.camera_pose(t))
        outside = (uv[..., 0].max(1) < 0) | (uv[..., 0].min(1) > K.width) | (uv[..., 1].max(1) < 0) | (uv[..., 1].min(1) > K.height)
        assert outside.sum() > 10, "the test needs parts outside the image"
        a, b = culled.render(t), every.render(t)
        np.testing.assert_array_equal(a.bgr, b.bgr)
        np.testing.assert_array_equal(a.ids, b.ids)
        assert [vars(x) for x in a.boxes] == [vars(x) for x in b.boxes]
        assert [vars(x) for x in culled.truth_boxes(t)] == [vars(x) for x in every.truth_boxes(t)]
        # without the truth, no id buffer is drawn and the colours are the same
        c = culled.render(t, with_truth=False)
        assert c.ids is None and c.boxes == []
        np.testing.assert_array_equal(c.bgr, a.bgr)
