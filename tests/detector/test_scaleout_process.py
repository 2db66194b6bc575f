"""Two real detector processes over real Zenoh split one stream of synced frames: one joins while the
other runs, then the first stops; every frame after the cold start is detected exactly once, and a
corrupt image in the stream is counted and skipped."""

import os
import signal
import threading
import time
from collections import Counter
from contextlib import contextmanager

import numpy as np
import pytest

from shared import keys
from shared.bus import ZenohBus
from shared.schemas import Detections, Header, Image, PointCloud, Status, SyncedFrame
from shared.service import wait_for
from shared.testing import free_port, peer_env, peer_settings, spawn

MS = 1_000_000
ROBOT, CAM = "zs", "c0"


class Stream:
    """Publishes SyncedFrames at ``hz`` from a thread; ``corrupt_next`` breaks the next frame's JPEG."""

    def __init__(self, bus, hz=5.0):
        self.pub = bus.publisher(keys.frame(ROBOT, CAM), SyncedFrame)
        self.period = 1 / hz
        self.fid = 0
        self.corrupt_next = False
        self.corrupt: list[int] = []
        self.stop = threading.Event()
        self.rng = np.random.default_rng(0)
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _frame(self):
        stamp = time.time_ns()
        img = Image.from_bgr(self.rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                             Header(stamp_ns=stamp, frame_id="camera", seq=self.fid))
        if self.corrupt_next:
            img = Image(header=img.header, encoding="jpeg", width=64, height=48, data=img.data[: len(img.data) // 3])
            self.corrupt.append(self.fid)
            self.corrupt_next = False
        return SyncedFrame(header=Header(stamp_ns=stamp, frame_id="camera", seq=self.fid, sync_id=self.fid),
                           image=img, cloud=PointCloud.empty(Header(stamp_ns=stamp, frame_id="livox")),
                           interval_ns=0)

    def _run(self):
        nxt = time.monotonic()
        while not self.stop.is_set():
            self.pub.put(self._frame())
            self.fid += 1
            nxt += self.period
            self.stop.wait(max(0.0, nxt - time.monotonic()))



class Collected:
    """Detections received by the test's own subscriber (filled from the Zenoh worker thread)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.items: list[Detections] = []

    def add(self, d: Detections) -> None:
        with self._lock:
            self.items.append(d)

    def by(self, inst: str) -> list[int]:
        """Frame ids detected by instance ``inst``, in arrival order."""
        with self._lock:
            return [d.header.sync_id for d in self.items if d.instance == inst]

class Rig:
    """The test's own session (a peer the detectors connect to), what it collects, the frame
    stream, and the detector processes it starts (``start``); closed by `detector_rig`."""

    def __init__(self, bus, tmp_path, env):
        self.bus, self.env = bus, env
        self.got = Collected()
        self.by = self.got.by
        bus.subscribe(keys.detections(ROBOT, CAM), Detections, self.got.add, mode="fifo", depth=256)
        self.stream = Stream(bus)
        self.logs = {n: tmp_path / f"det-{n}.log" for n in "abhn"}
        self.procs, self.ports = {}, {}

    def start(self, name, after=()):
        """Spawn detector ``name``, connected to the test's session and to the instances ``after``."""
        self.ports[name] = free_port()
        env = peer_env(self.ports[name], (self.env["_port"], *(self.ports[n] for n in after)),
                       CABBAGE_INSTANCE=name, **{k: v for k, v in self.env.items() if k != "_port"})
        self.procs[name] = spawn(["-m", "services.detector"], env, self.logs[name])


@contextmanager
def detector_rig(tmp_path, ckpt, **env):
    """Yield a `Rig`; on exit stop the stream and SIGTERM (then wait for) every detector left."""
    p0 = free_port()
    env = {"CABBAGE_ROBOT": ROBOT, "CABBAGE_CAM": CAM, "CABBAGE_BACKEND": "torch", "CABBAGE_WEIGHTS": str(ckpt),
           "CABBAGE_IMGSZ": "64", "CABBAGE_POLL_MS": "100", "CABBAGE_JOIN_GRACE_MS": "500",
           "CABBAGE_STATUS_PERIOD_S": "1", **env, "_port": p0}
    with ZenohBus.open(peer_settings(listen_port=p0)) as bus:
        rig = Rig(bus, tmp_path, env)
        try:
            yield rig
        finally:
            rig.stream.stop.set()
            for p in rig.procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in rig.procs.values():
                p.wait(10)


def test_two_instances_split_the_stream_through_a_join_and_a_stop(tiny_ckpt, tmp_path):
    with detector_rig(tmp_path, tiny_ckpt, CABBAGE_CONF="0.0005", CABBAGE_MAX_DET="3",
                      CABBAGE_LEAVE_GRACE_MS="500") as rig:
        bus, stream, procs, logs, by = rig.bus, rig.stream, rig.procs, rig.logs, rig.by
        rig.start("a")
        assert wait_for(lambda: bus.alive(keys.alive(ROBOT, "detector", "a"), 0.5), 40), logs["a"].read_text()
        stream.thread.start()
        assert wait_for(lambda: len(by("a")) >= 3, 30), logs["a"].read_text()
        rig.start("b", after=("a",))
        assert wait_for(lambda: len(by("b")) >= 4, 40), logs["b"].read_text()
        # both share the stream before a leaves (on a loaded machine a may lag behind b's start)
        assert wait_for(lambda: any(f > min(by("b")) for f in by("a")), 20), (by("a"), by("b"))
        procs["a"].send_signal(signal.SIGTERM)
        assert procs["a"].wait(10) == 0, logs["a"].read_text()
        stop_fid = stream.fid
        time.sleep(0.6)
        stream.corrupt_next = True
        assert wait_for(lambda: sum(f > stop_fid + 6 for f in by("b")) >= 4, 20), logs["b"].read_text()
        stream.stop.set()
        stream.thread.join(2)
        last = stream.fid - 1
        assert wait_for(lambda: max(by("b")) >= last - 1, 5)
        time.sleep(0.5)
        (_, st_b), = bus.get(keys.status(ROBOT, "detector", "b"), Status)
    a, b = by("a"), by("b")
    first = min(a)
    counts = Counter(a + b)
    expected = [f for f in range(first, last) if f not in stream.corrupt]
    assert [f for f in expected if counts[f] != 1] == [], (sorted(a), sorted(b))
    assert all(counts[f] == 0 for f in stream.corrupt) and len(stream.corrupt) == 1
    assert len(b) > 4 and any(f < stop_fid for f in b)  # b took part while both ran
    assert any(f > min(b) for f in a)  # ... and so did a
    assert st_b.counters["frames.corrupt"] == 1 and st_b.counters.get("frames.skipped", 0) == 0
    assert st_b.info["members"]["a"]["leave_ns"] is not None  # a left gracefully, announced


@pytest.mark.slow
def test_a_killed_instance_loses_no_frame_of_the_other_and_its_own_are_taken_over_or_counted(tiny_ckpt, tmp_path):
    with detector_rig(tmp_path, tiny_ckpt) as rig:
        bus, stream, procs, logs, by = rig.bus, rig.stream, rig.procs, rig.logs, rig.by
        rig.start("a")
        rig.start("b", after=("a",))
        for n in "ab":
            assert wait_for(lambda n=n: bus.alive(keys.alive(ROBOT, "detector", n), 0.5), 40), logs[n].read_text()
        stream.thread.start()
        assert wait_for(lambda: len(by("a")) >= 4 and len(by("b")) >= 4, 40), logs["b"].read_text()
        procs["b"].kill()
        procs["b"].wait(5)
        kill_fid = stream.fid
        assert wait_for(lambda: sum(f > kill_fid + 3 for f in by("a")) >= 6, 20), logs["a"].read_text()
        stream.stop.set()
        stream.thread.join(2)
        last = stream.fid - 1
        assert wait_for(lambda: max(by("a")) >= last - 1, 5)
        (_, st_a), = bus.get(keys.status(ROBOT, "detector", "a"), Status)
    a, b = by("a"), by("b")
    counts = Counter(a + b)
    first = max(min(a), min(b))
    missing = [f for f in range(first, last) if counts[f] == 0]
    assert [f for f, c in counts.items() if c > 1] == []
    assert st_a.counters["shard.crashed_peers"] == 1
    # Frames b had in hand or that reached it before a noticed are either taken over by a or, where
    # several waited at once, skipped by the newest-frame rule; both are counted.
    assert len(missing) <= st_a.counters.get("frames.skipped", 0), (missing, st_a.counters)
    assert all(counts[f] == 1 for f in range(kill_fid + 3, last))


def test_a_hung_instance_is_covered_while_its_token_stays_and_taken_back_when_it_resumes(tiny_ckpt, tmp_path):
    """SIGSTOP one of three: its token outlives it for the router's lease (seconds), and its share of
    the frames was detected by nobody all that time. The others close it once it has published
    nothing for 5 frames and take over what they held of it; at SIGCONT its first publish makes it a
    member again, and each frame has one detector once more."""
    with detector_rig(tmp_path, tiny_ckpt, CABBAGE_STALL_FRAMES="5") as rig:
        bus, stream, procs, logs, by = rig.bus, rig.stream, rig.procs, rig.logs, rig.by
        rig.start("a")
        rig.start("h", after=("a",))
        rig.start("n", after=("a", "h"))
        for n in "ahn":
            assert wait_for(lambda n=n: bus.alive(keys.alive(ROBOT, "detector", n), 0.5), 40), logs[n].read_text()
        stream.thread.start()
        assert wait_for(lambda: all(len(by(n)) >= 3 for n in "ahn"), 40), {n: by(n) for n in "ahn"}
        shared_from = stream.fid + 3  # all three detect by now, each with the others in its table
        time.sleep(0.6)
        os.kill(procs["h"].pid, signal.SIGSTOP)
        hang = stream.fid
        def stalled(n):
            return [s.counters.get("shard.stalled_peers", 0) for _, s in
                    bus.get(keys.status(ROBOT, "detector", n), Status, timeout=1.0)] == [1]

        try:  # until both have closed it (its first frame in the hang may come late: the hash's luck)
            assert wait_for(lambda: stalled("a") and stalled("n"), 20)
            time.sleep(0.4)
        finally:
            os.kill(procs["h"].pid, signal.SIGCONT)
        resume = stream.fid
        assert wait_for(lambda: any(f > resume + 2 for f in by("h")), 20), logs["h"].read_text()
        healed = stream.fid + 3
        time.sleep(2.0)
        stream.stop.set()
        stream.thread.join(2)
        last = stream.fid - 1
        assert wait_for(lambda: max(by("a") + by("h") + by("n")) >= last - 1, 5)
        st = {n: s for n in "an" for _, s in bus.get(keys.status(ROBOT, "detector", n), Status)}
    counts = Counter(by("a") + by("h") + by("n"))
    assert [f for f in range(shared_from, last - 1) if counts[f] == 0] == [], (hang, resume, sorted(counts))
    assert [f for f in range(healed, last - 1) if counts[f] != 1] == [], (healed, counts)
    for n in "an":
        c = st[n].counters
        assert c["shard.stalled_peers"] == 1 and c["shard.resumed_peers"] == 1, (n, c)
    assert sum(st[n].counters.get("frames.taken_over", 0) for n in "an") >= 1
