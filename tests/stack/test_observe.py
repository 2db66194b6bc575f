"""The observer behind `cabbage demo` and `cabbage bench stack`: what it counts, and when it stops."""

import time

import numpy as np
import pytest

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

    def objects(t, x, sigma_m=None):
        o = Object3D(detection=0, class_id=0, class_name="cabbage", score=0.9, box=(0, 0, 10, 10),
                     position_lidar=(x, 0.0, 0.0), sigma_m=sigma_m)
        return Objects(header=Header(stamp_ns=t, frame_id="livox", sync_id=t), detections_stamp_ns=t,
                       n_detections=1, objects=[o], cloud_end_ns=t)

    bus.put(keys.sim_truth("r1"), truth(T, 1.00, None))  # an edge at T
    bus.put(keys.sim_truth("r1"), truth(T + 100_000_000, 1.10, 1.0))
    bus.put(keys.objects("r1", "cam0"), objects(T + 100_000_000, 1.101, sigma_m=0.002))
    bus.put(keys.objects("r1", "cam0"), objects(T + 50_000_000, 1.05))
    obs.score()
    sc = obs.plants[7]
    np.testing.assert_allclose(np.array(sc.truth)[:, 0], [1.10, 1.05])
    assert sc.slope == [1.0, np.inf]
    assert sc.sigma == [2.0, np.inf]  # mm, as published; none published: inf, outside any gate


def test_split_by_sigma_reports_what_a_consumer_filtering_on_it_gets():
    import numpy as np

    from services.stack.demo import split_by_sigma

    err = np.array([1.0, 3.0, 30.0, 4.0, 60.0])
    sigma = np.array([1.0, 2.9, 4.0, np.inf, 9.0])
    text = split_by_sigma(err, sigma)
    assert "sigma_m <= 3 mm: 40%, |err| p50 2.0 p95 2.9 mm, 100% within 10 mm" in text
    assert "sigma_m <= 5 mm: 60%, |err| p50 3.0 p95 27.3 mm, 67% within 10 mm" in text
    assert split_by_sigma(err, np.full(5, np.inf)) == "sigma_m <= 3 mm: none; sigma_m <= 5 mm: none"


def test_stage_latencies_name_each_stage_from_the_services_status():
    from services.stack.demo import stage_latencies
    from shared.schemas import Status

    def st(service, lat):
        return Status(service=service, instance="0", robot="r", pid=1, uptime_s=1.0,
                      latency_ms={k: {"p50": p50, "p90": 0.0, "p99": p99, "max": p99, "n": 10.0}
                                  for k, (p50, p99) in lat.items()})

    rows = [("r", "fusion", "sim", st("fusion", {"frame_in": (55.6, 64.2), "detections_in": (52.4, 74.6),
                                                 "end_to_end": (40.0, 55.0)})),
            ("r", "detector", "0", st("detector", {"infer": (30.2, 51.0)})),
            ("r", "sync", "0", st("sync", {"interval": (1.0, 2.0)})),
            ("r", "camera", "sim", None)]  # alive, but its status did not answer
    assert stage_latencies(rows) == ("stages (each service's own latencies since it started): "
                                     "detector infer p50 30 p99 51 ms; fusion detections_in p50 52 p99 75 ms; "
                                     "fusion end_to_end p50 40 p99 55 ms; fusion frame_in p50 56 p99 64 ms")
    assert stage_latencies(rows[2:]) == "no stage latencies"
    # replicas (--scale detector=2) are told apart by instance
    two = [("r", "detector", "vm-11", st("detector", {"infer": (30.2, 51.0)})),
           ("r", "detector", "vm-12", st("detector", {"infer": (33.0, 60.0)}))]
    assert stage_latencies(two) == ("stages (each service's own latencies since it started): "
                                    "detector/vm-11 infer p50 30 p99 51 ms; detector/vm-12 infer p50 33 p99 60 ms")


def test_objects_without_range_outside_the_lidars_circle_are_told_apart():
    """With the scene at hand the observer says which objects had no range because their box-centre
    ray leaves the Mid-40's 38.4 degree circle (the image's corners) and which had none inside it."""
    from shared.schemas import Object3D, SimTruth

    bus = FakeBus()
    obs = Observer(bus, "r1", sim_url="sim://field?fps=10&scale=0.5")  # 812 x 620 images
    t = obs.sim.start_ns + 20 * 1_000_000_000

    def no_range(box):
        return Object3D(detection=0, class_id=0, class_name="cabbage", score=0.9, box=box, status="no-range")

    # centre ray at the image centre (about 4 deg off the LiDAR's axis), at a corner (28 deg), at the
    # bottom edge (20 deg, just outside the 19.2 deg half-angle), and one located object (not counted)
    objs = [no_range((396, 300, 416, 320)), no_range((0, 0, 10, 10)), no_range((396, 590, 416, 610)),
            Object3D(detection=3, class_id=0, class_name="cabbage", score=0.9, box=(0, 0, 10, 10),
                     position_lidar=(1.0, 0.0, 0.0))]
    bus.put(keys.sim_truth("r1"), SimTruth(header=Header(stamp_ns=t, frame_id="field"), plants=[]))
    bus.put(keys.objects("r1", "cam0"), Objects(header=Header(stamp_ns=t, frame_id="livox", sync_id=1),
                                                detections_stamp_ns=t, n_detections=4, objects=objs,
                                                cloud_end_ns=t))
    obs.score()
    assert (obs.n_objects, obs.n_no_range, obs.n_no_range_outside_fov) == (4, 3, 2)


def test_a_minute_of_truth_leaves_the_collector_little_to_walk():
    """The observer stamps each arrival, so a long pass of the cyclic collector in its process reads
    as the stack's latency: the minute of truth it keeps is held as arrays, a few objects per
    message (as SimTruth models of 40 plants: 86 per message; in the demo 35-140 ms passes every 7 s)."""
    import gc

    from shared.schemas import PlantTruth, SimTruth

    bus = FakeBus()
    obs = Observer(bus, "r1")
    T = 1_700_000_000_000_000_000

    def truth(t):
        return SimTruth(header=Header(stamp_ns=t, frame_id="field"), plants=[
            PlantTruth(id=i, position_field=(i, 0, 0), top_lidar=(1, i, 0), head_lidar=(1, i, 0), top_cam=(i, 0, 1),
                       head_cam=(i, 0, 1), box=(0, 0, 10, 10), ray_hit_lidar=(1.0, 0.01 * i, 0.0),
                       ray_hit_cam=(0.01 * i, 0, 1.0), ray_hit_mm_per_px=1.0) for i in range(40)])

    gc.collect()
    before = len(gc.get_objects())
    for k in range(600):  # as the bus hands them over (a FakeBus keeps what was put)
        obs._on_truth(truth(T + k * 100_000_000))
    gc.collect()
    held = len(gc.get_objects()) - before
    assert len(obs.truth_msgs) > 500
    assert held < 5 * len(obs.truth_msgs), held  # as SimTruth models: 51,601
    hits = obs._truth_at(np.array(sorted(obs.truth_msgs)), obs.truth_msgs, T + 550_000_000)
    assert sorted(hits) == list(range(40)) and hits[3][0][1] == pytest.approx(0.03)


def test_the_demo_report_keeps_every_figure_whole_at_80_columns():
    """A pipe or an ssh session gives `cabbage demo` 80 columns: the plants table fits, no figure cut."""
    import io

    from rich.console import Console

    from services.stack.demo import _print_report
    from shared.schemas import Object3D, PlantTruth, SimTruth

    bus = FakeBus()
    obs = Observer(bus, "r1")
    T = 1_700_000_000_000_000_000
    far = (-2.5063, -1.5131, -1.2172)  # a wide row: four-digit truths with their signs
    for k in range(120):
        t = T + k * 100_000_000
        p = PlantTruth(id=136, position_field=(0, 0, 0), top_lidar=far, head_lidar=far, top_cam=(0, 0, 1),
                       head_cam=(0, 0, 1), box=(0, 0, 10, 10), ray_hit_lidar=far, ray_hit_cam=(0, 0, 1),
                       ray_hit_mm_per_px=1.0)
        bus.put(keys.sim_truth("r1"), SimTruth(header=Header(stamp_ns=t, frame_id="field"), plants=[p]))
        o = Object3D(detection=0, class_id=0, class_name="cabbage", score=0.9, box=(0, 0, 10, 10),
                     position_lidar=(far[0] + 0.0144, far[1] - 0.040, far[2] + 0.0111), sigma_m=0.002)
        bus.put(keys.objects("r1", "cam0"), Objects(header=Header(stamp_ns=t, frame_id="livox", sync_id=k),
                                                    detections_stamp_ns=t, n_detections=1, objects=[o], cloud_end_ns=t))
    obs.score()
    con = Console(width=80, record=True, file=io.StringIO())
    _print_report(obs, [], {}, con)
    text = con.export_text()
    row = next(ln.split() for ln in text.splitlines() if ln.split()[:1] == ["136"])
    assert row[2:9] == ["120", "-2506", "-1513", "-1217", "+14.4", "-40.0", "+11.1"], text
    assert "…" not in text, text


def test_the_rate_is_over_the_window_so_a_stall_shows():
    """Three frames in a burst, then nothing: the spacing of the frames that came said hundreds of
    Hz; the window they came in says a few."""
    bus = FakeBus()
    obs = Observer(bus, "r1")
    for i in range(3):
        bus.put(keys.objects("r1", "cam0"), _objects(i, 40.0))
    time.sleep(0.5)
    obs.close()
    assert 0 < obs.rate_hz() <= 3 / 0.5
    time.sleep(0.2)
    assert obs.rate_hz() == pytest.approx(3 / (obs.closed_at - obs.t0))  # the window ended at close()


def test_objects_waiting_for_truth_that_never_comes_are_bounded():
    from services.stack import observe

    bus = FakeBus()
    obs = Observer(bus, "r1")
    for i in range(observe.MAX_PENDING + 25):
        bus.put(keys.objects("r1", "cam0"), _objects(i, 40.0))
    assert len(obs._pending) == observe.MAX_PENDING and obs.unscored == 25
    assert obs._pending[-1][0].header.seq == observe.MAX_PENDING + 24  # the newest are kept


def test_the_demo_names_restarts_and_failures_and_fails_on_them():
    import io
    from types import SimpleNamespace

    from rich.console import Console

    from services.stack.demo import _stack_held

    def launcher(failures, starts):
        return SimpleNamespace(failures=lambda: failures,
                               procs={n: SimpleNamespace(starts=s) for n, s in starts.items()})

    con = Console(file=io.StringIO(), width=200)
    assert _stack_held(con, launcher({}, {"fusion-sim": 1, "sync-sim": 1}))
    assert con.file.getvalue() == ""
    assert not _stack_held(con, launcher({"fusion-sim": "gave up after 5 restarts (last exit code 1)"},
                                         {"fusion-sim": 6, "sync-sim": 2}))
    text = con.file.getvalue()
    assert "restarted during the run: fusion-sim x5, sync-sim x1" in text
    assert "fusion-sim gave up after 5 restarts (last exit code 1)" in text
