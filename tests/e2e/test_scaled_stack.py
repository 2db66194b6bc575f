"""The simulated stack with two detectors (`cabbage up --scale detector=2`): they share the frames,
each frame detected by one of them, and fusion fuses what both publish."""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest

from shared import keys
from shared.schemas import Detections
from tests.e2e.conftest import running_stack

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def scaled(tmp_path_factory):
    yield from running_stack(tmp_path_factory.mktemp("scaled"), ("detector=2",))


def test_two_detectors_share_the_frames_each_frame_detected_once(scaled):
    cam = next(n.env["CABBAGE_CAM"] for n in scaled.nodes if n.name == "detector")
    lock, seen = threading.Lock(), []

    def add(d: Detections) -> None:
        with lock:
            seen.append((d.instance, d.header.sync_id))

    scaled.bus.subscribe(keys.detections(scaled.robot, cam), Detections, add, mode="fifo", depth=256)
    time.sleep(5)  # both have joined by now (the join grace is 0.5 s), and their polls settled
    with lock:
        seen.clear()
    t0 = time.monotonic()
    n0 = len(scaled.observer.frame_times)
    time.sleep(15)
    window = time.monotonic() - t0
    with lock:
        got = list(seen)
    fused = (len(scaled.observer.frame_times) - n0) / window
    by_instance = Counter(inst for inst, _ in got)
    per_frame = Counter(fid for _, fid in got)
    twice = sorted(f for f, n in per_frame.items() if n > 1)
    report = (f"{len(per_frame)} frames detected in {window:.1f} s by {dict(by_instance)}; fused {fused:.1f} Hz; "
              f"detected twice: {twice}")
    print(report)
    assert len(by_instance) == 2 and min(by_instance.values()) >= 0.25 * len(per_frame), report
    # each frame has one detector; a peer taken for hung on a starved machine (an inference of
    # 10 frame periods) makes a few frames twice, never a lost one
    assert len(twice) <= 0.02 * len(per_frame), report
    assert len(per_frame) >= 8 * window and fused >= 8, report
