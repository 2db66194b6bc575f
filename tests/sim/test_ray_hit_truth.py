import numpy as np

from services.sim.geometry import project
from services.sim.render import CameraRenderer
from services.sim.sim import FieldSim


def test_ray_hit_truth_projects_to_the_box_centre_and_lies_on_its_plant():
    sim = FieldSim()
    r = CameraRenderer(sim.scene, sim.config.rig.intrinsics.scaled(0.25))
    t = 2.0
    truth = sim.truth(t, r.truth_boxes(t), r.K)
    boxed = [p for p in truth if p["box"] is not None]
    hit = [p for p in boxed if p["ray_hit_cam"] is not None]
    assert len(hit) >= len(boxed) // 2 > 0
    for p in hit:
        x0, y0, x1, y1 = p["box"]
        uv = project(np.array(p["ray_hit_cam"]), r.K)
        assert np.allclose(uv, [(x0 + x1) / 2, (y0 + y1) / 2], atol=0.05)
        # same point in both frames, through the extrinsic
        assert np.allclose(sim.extrinsic.apply(np.array(p["ray_hit_lidar"])), p["ray_hit_cam"], atol=1e-9)
        # on the plant: no farther from its head centre than the plant is wide
        assert np.linalg.norm(np.array(p["ray_hit_lidar"]) - np.array(p["head_lidar"])) < 0.5


def test_ray_hit_slope_is_how_far_the_truth_moves_for_a_pixel():
    """The slope is the largest move of the ray hit over the four one-pixel shifts of the box centre
    (inf where a shifted ray meets another object); a pixel turns the ray by at least cos^2(angle
    off the optical axis) / fx, which moves a hit at least range times that sideways (a surface
    square to the ray), more on a tilted one."""
    sim = FieldSim()
    r = CameraRenderer(sim.scene, sim.config.rig.intrinsics.scaled(0.5))
    t = 3.0
    boxes = r.truth_boxes(t)
    truth = {p["id"]: p for p in sim.truth(t, boxes, r.K)}
    slopes = sim.ray_hit_slopes(t, boxes, r.K)
    xyxy = np.array([b.xyxy for b in boxes])
    centre = np.stack([(xyxy[:, 0] + xyxy[:, 2]) / 2, (xyxy[:, 1] + xyxy[:, 3]) / 2], 1)
    moves = []
    p0, of0 = sim.pixel_hits(t, centre, r.K)
    for step in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        p, of = sim.pixel_hits(t, centre + np.array(step, float), r.K)
        m = np.linalg.norm(p - p0, axis=1) * 1e3
        moves.append(np.where(of == of0, m, np.inf))
    # cast one by one here, in one batch there: the height-field march takes its step count from
    # the batch's longest ray, so the two agree to a fraction of a millimetre, not bit for bit
    expect = np.max(moves, axis=0)
    same = np.isfinite(expect) == np.isfinite(slopes)
    assert same.mean() >= 0.9
    np.testing.assert_allclose(slopes[same & np.isfinite(slopes)], expect[same & np.isfinite(expect)], atol=0.5)
    finite = np.isfinite(slopes)
    assert (slopes <= 3).any() and (slopes > 3).any()  # faces square to the camera, and leaves seen edge-on
    for k, b in enumerate(boxes):
        tp = truth[b.plant]
        if tp["ray_hit_cam"] is None:
            continue
        assert tp["ray_hit_mm_per_px"] == slopes[k]
        if finite[k]:
            pc = np.array(tp["ray_hit_cam"])
            cos = pc[2] / np.linalg.norm(pc)
            lateral = np.linalg.norm(pc) * cos * cos / max(r.K.fx, r.K.fy) * 1e3
            assert slopes[k] >= 0.99 * lateral, (slopes[k], lateral)


def test_ray_hit_slope_means_the_same_at_every_render_scale():
    """The slope's pixel is one of the camera at half size, whatever size the frames are drawn at:
    boxes of the same plants at quarter and half size give the same slopes (one pixel of the quarter-
    size image would turn the ray twice as far and double them)."""
    sim = FieldSim()
    by_scale: dict[float, dict] = {0.25: {}, 0.5: {}}
    for scale, found in by_scale.items():
        r = CameraRenderer(sim.scene, sim.config.rig.intrinsics.scaled(scale))
        for t in (2.0, 3.0, 4.0, 5.0):
            # boxes clipped at the image border differ between sizes (their edge is the last pixel)
            boxes = [b for b in r.truth_boxes(t) if b.truncated == 0.0]
            found.update(zip(((t, b.plant) for b in boxes), sim.ray_hit_slopes(t, boxes, r.K)))
    common = sorted(set(by_scale[0.25]) & set(by_scale[0.5]))
    assert len(common) >= 20
    q = np.array([by_scale[0.25][k] for k in common])
    h = np.array([by_scale[0.5][k] for k in common])
    both = np.isfinite(q) & np.isfinite(h)
    assert both.mean() >= 0.8 and (np.isfinite(q) == np.isfinite(h)).mean() >= 0.9
    np.testing.assert_allclose(q[both], h[both], rtol=0.05, atol=0.5)
