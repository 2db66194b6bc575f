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
