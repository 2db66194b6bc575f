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
