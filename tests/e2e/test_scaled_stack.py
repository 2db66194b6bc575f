"""The simulated stack with two detectors (`cabbage up --scale detector=2`): they share the frames,
each frame detected by one of them, and fusion fuses what both publish."""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest

from services.fusion.service import FusionSettings
from shared import keys
from shared.schemas import Detections, Status
from shared.service import wait_for
from tests.e2e.conftest import running_stack

pytestmark = pytest.mark.e2e

# where a frame nobody detected is counted, by its owner (its peers count it too, as held_expired)
DROPS = ("frames.skipped", "frames.takeover_dropped")
# A detector counts a drop as the frame arrives; fusion counts the frame unused when it leaves its
# hold, max_frames (16) frames later: 1.6 s at 10 Hz. Fusion's counters are read that much after the
# detectors' at each end of the window, so both count the same frames.
FUSION_LAG_S = FusionSettings.model_fields["max_frames"].default / 10 + 0.4


@pytest.fixture(scope="module")
def scaled(tmp_path_factory):
    yield from running_stack(tmp_path_factory.mktemp("scaled"), ("detector=2",))


def _counters(stack, service: str) -> dict[str, Counter]:
    return {s.instance: Counter(s.counters) for _, s in
            stack.bus.get(keys.service_status(stack.robot, service), Status, timeout=2.0)}


def test_two_detectors_share_the_frames_each_frame_detected_once(scaled):
    cam = next(n.env["CABBAGE_CAM"] for n in scaled.nodes if n.name == "detector")
    lock, seen = threading.Lock(), []

    def add(d: Detections) -> None:
        with lock:
            seen.append((d.instance, d.header.sync_id))

    scaled.bus.subscribe(keys.detections(scaled.robot, cam), Detections, add, mode="fifo", depth=256)
    assert wait_for(lambda: len({i for i, _ in list(seen)}) == 2, 30), (seen[-5:], scaled.logs())
    time.sleep(2)  # past the newcomer's join, with its peer's polls settled
    det0 = _counters(scaled, "detector")
    with lock:
        seen.clear()
    t0 = time.monotonic()
    n0 = len(scaled.observer.frame_times)
    time.sleep(FUSION_LAG_S)
    fus0 = _counters(scaled, "fusion")
    time.sleep(15 - FUSION_LAG_S)
    window = time.monotonic() - t0
    fused = (len(scaled.observer.frame_times) - n0) / window
    with lock:
        got = list(seen)
    det1 = _counters(scaled, "detector")
    time.sleep(FUSION_LAG_S)
    fus1 = _counters(scaled, "fusion")
    by_instance = Counter(inst for inst, _ in got)
    per_frame = Counter(fid for _, fid in got)
    twice = sorted(f for f, n in per_frame.items() if n > 1)
    dropped = sum(det1[i][k] - det0.get(i, Counter())[k] for i in det1 for k in DROPS)
    unused = sum(fus1[i]["join.frames_unused"] - fus0.get(i, Counter())["join.frames_unused"] for i in fus1)
    report = (f"{len(per_frame)} frames detected in {window:.1f} s by {dict(by_instance)}; fused {fused:.1f} Hz; "
              f"detected twice: {twice}; fusion's frames with no detections: {unused}, the detectors' drops: "
              f"{dropped}")
    print(report)
    restarted = {n: p.starts for n, p in scaled.launcher.procs.items() if p.starts != 1}
    assert not restarted and set(det1) == set(by_instance), (restarted, report)
    assert len(by_instance) == 2 and min(by_instance.values()) >= 0.25 * len(per_frame), report
    # each frame has one detector; a peer taken for hung on a starved machine (an inference of
    # 10 frame periods) makes a few frames twice
    assert len(twice) <= 0.02 * len(per_frame), report
    # a frame nobody detected is one its detector counted (skipped while busy, a takeover dropped);
    # the window's edges may split one such pair
    assert unused <= dropped + 2, report
    assert len(per_frame) >= 8 * window and fused >= 8, report
