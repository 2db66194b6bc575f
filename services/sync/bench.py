"""``cabbage bench sync``: cost per message of the approximate-time policy.

Workloads: N topics (camera 30 Hz, LiDAR 10 Hz, then 20 and 15 Hz) with 15 % period jitter and a
random 0-30 ms transport lag per message, so arrival interleaves across topics as on a real bus.
``steady`` pairs as it goes; ``stalled`` delays one topic by 2 s, so every other queue fills to its
size and drops: the worst case of the O(queue) search. Each figure is the median over repeats of
(total time / messages); p99 is over single ``add`` calls. All configurations run side by side in
one process, so the ratios between them hold on any machine.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from services.sync.policy import ApproximateTimeSync

MS = 1_000_000
RATES_HZ = (30.0, 10.0, 20.0, 15.0)
BUDGET_US = 50.0  # DESIGN.md: sync <= 50 us per message


def workload(n_topics: int, messages: int, stalled: bool, seed: int = 0) -> list[tuple[int, int]]:
    """(topic, stamp_ns) in arrival order."""
    rng = np.random.default_rng(seed)
    rates = RATES_HZ[:n_topics]
    duration_s = messages / sum(rates)
    events = []
    for topic, hz in enumerate(rates):
        period = 1e9 / hz
        count = int(duration_s * hz)
        stamps = (np.cumsum(np.full(count, period) + rng.normal(0, 0.15 * period, count).clip(-0.5 * period))).astype(np.int64)
        lag = rng.uniform(0, 30, count) * MS
        if stalled and topic == 1:
            lag += 2000 * MS
        arrival = np.maximum.accumulate(stamps + lag) + np.arange(count)
        events += [(int(a), topic, int(s)) for a, s in zip(arrival, stamps)]
    events.sort()
    return [(t, s) for _, t, s in events]


def time_config(n_topics: int, queue: int, stalled: bool, messages: int, repeat: int) -> dict[str, float]:
    """Median us/message over ``repeat`` runs, and p99 of single adds, for one configuration."""
    order = workload(n_topics, messages, stalled)
    per_msg = []
    sets = 0
    for _ in range(repeat):
        sync = ApproximateTimeSync(n_topics, queue, max_interval_ns=50 * MS)
        add = sync.add
        t0 = time.perf_counter()
        for topic, stamp in order:
            add(topic, stamp, None)
        per_msg.append((time.perf_counter() - t0) / len(order) * 1e6)
        sets = sync.counters.sets
    sync = ApproximateTimeSync(n_topics, queue, max_interval_ns=50 * MS)
    single = np.empty(len(order))
    clock = time.perf_counter_ns
    for i, (topic, stamp) in enumerate(order):
        t0 = clock()
        sync.add(topic, stamp, None)
        single[i] = clock() - t0
    return {"us_per_msg": statistics.median(per_msg), "p99_us": float(np.percentile(single, 99)) / 1e3,
            "messages": float(len(order)), "sets": float(sets)}


def run(messages: int = 20_000, repeat: int = 5) -> list[dict]:
    rows = []
    for stalled in (False, True):
        for n in (2, 4):
            for q in (10, 100):
                r = time_config(n, q, stalled, messages, repeat)
                rows.append({"workload": "stalled" if stalled else "steady", "topics": n, "queue": q, **r})
    return rows


def window_figures(points: int = 10_000, repeat: int = 200) -> dict[str, float]:
    """Window mode: median us to cut +-20 ms around an image out of two 100 ms clouds of ``points``."""
    from services.sync.window import WindowSync
    from shared.schemas import Header, PointCloud

    rng = np.random.default_rng(0)

    def cloud(k: int) -> PointCloud:
        return PointCloud(header=Header(stamp_ns=k * 100 * MS, frame_id="livox", seq=k), device_stamp_ns=0,
                          xyz=rng.normal(size=(points, 3)).astype(np.float32),
                          reflectivity=rng.integers(0, 255, points).astype(np.uint8), tag=np.zeros(points, np.uint8),
                          t_offset_ns=np.sort(rng.integers(0, 100 * MS, points)).astype(np.uint32))

    ws = WindowSync(20 * MS, max_clouds=3, max_pending=repeat + 1)
    for k in range(3):
        ws.add_cloud(cloud(k))
    times = []
    for i in range(repeat):
        stamp = int(100 * MS + (i % 50) * MS)  # straddles the frame 0 / frame 1 boundary
        t0 = time.perf_counter()
        out = ws.add_image(stamp)
        times.append((time.perf_counter() - t0) * 1e6)
        assert len(out) == 1
    return {"us_per_image": statistics.median(times), "points_kept": float(len(out[0].cloud))}


def run_bench(args) -> int:
    """Entry point of ``cabbage bench sync``."""
    rows = run(args.messages, args.repeat)
    base = {(r["workload"], r["topics"]): r["us_per_msg"] for r in rows if r["queue"] == 10}
    print(f"sync policy, {args.messages} messages per run, median of {args.repeat} runs")
    print(f"{'workload':<9}{'topics':>7}{'queue':>7}{'us/msg':>9}{'p99 us':>9}{'x q10':>7}{'/budget':>9}{'sets':>7}")
    for r in rows:
        ratio = r["us_per_msg"] / base[(r["workload"], r["topics"])]
        print(f"{r['workload']:<9}{r['topics']:>7}{r['queue']:>7}{r['us_per_msg']:>9.2f}{r['p99_us']:>9.1f}"
              f"{ratio:>7.2f}{r['us_per_msg'] / BUDGET_US:>9.3f}{int(r['sets']):>7}")
    w = window_figures()
    print(f"window mode: {w['us_per_image']:.0f} us per image to cut +-20 ms from 2 of 3 held 10k-point clouds "
          f"({int(w['points_kept'])} points kept)")
    return 0
