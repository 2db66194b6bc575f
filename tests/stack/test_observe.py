"""The observer behind `cabbage demo` and `cabbage bench stack`: what it counts, and when it stops."""

import time

from services.stack.observe import Observer
from shared import keys
from shared.fakebus import FakeBus
from shared.schemas import Header, Objects


def _objects(seq: int, age_ms: float) -> Objects:
    now = time.time_ns()
    return Objects(header=Header(stamp_ns=now, frame_id="livox", seq=seq, sync_id=seq), detections_stamp_ns=now,
                   n_detections=0, objects=[], cloud_end_ns=now - int(age_ms * 1e6))


def test_objects_after_close_are_not_counted():
    bus = FakeBus()
    obs = Observer(bus, "r1")
    for i in range(3):
        bus.put(keys.objects("r1", "cam0"), _objects(i, 40.0))
    obs.close()  # e.g. the demo now asks every service for its status, then stops the stack
    bus.put(keys.objects("r1", "cam0"), _objects(3, 900.0))
    obs.score()
    assert obs.frames == 3 and len(obs.latency_ms) == 3
    assert max(obs.latency_ms) < 900.0


def test_an_object_on_a_truth_instant_takes_that_truth_and_its_slope():
    """Objects carry the camera's stamps, and the truth comes on the same grid: an object at a truth
    instant is scored against that message alone (its slope too), one between two against both."""
    import numpy as np

    from shared.schemas import Object3D, PlantTruth, SimTruth

    bus = FakeBus()
    obs = Observer(bus, "r1")
    T = 1_700_000_000_000_000_000

    def truth(t, x, slope):
        p = PlantTruth(id=7, position_field=(0, 0, 0), top_lidar=(x, 0, 0), head_lidar=(x, 0, 0),
                       top_cam=(0, 0, x), head_cam=(0, 0, x), box=(0, 0, 10, 10), ray_hit_lidar=(x, 0, 0),
                       ray_hit_cam=(0, 0, x), ray_hit_mm_per_px=slope)
        return SimTruth(header=Header(stamp_ns=t, frame_id="field"), plants=[p])

    def objects(t, x):
        o = Object3D(detection=0, class_id=0, class_name="cabbage", score=0.9, box=(0, 0, 10, 10),
                     position_lidar=(x, 0.0, 0.0))
        return Objects(header=Header(stamp_ns=t, frame_id="livox", sync_id=t), detections_stamp_ns=t,
                       n_detections=1, objects=[o], cloud_end_ns=t)

    bus.put(keys.sim_truth("r1"), truth(T, 1.00, None))  # an edge at T
    bus.put(keys.sim_truth("r1"), truth(T + 100_000_000, 1.10, 1.0))
    bus.put(keys.objects("r1", "cam0"), objects(T + 100_000_000, 1.101))
    bus.put(keys.objects("r1", "cam0"), objects(T + 50_000_000, 1.05))
    obs.score()
    sc = obs.plants[7]
    np.testing.assert_allclose(np.array(sc.truth)[:, 0], [1.10, 1.05])
    assert sc.slope == [1.0, np.inf]
