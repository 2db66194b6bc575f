"""Window mode on clouds whose per-point times are known exactly."""

import numpy as np
import pytest

from services.sync.window import WindowInputError, WindowSync, cut_window
from shared.schemas import Header, PointCloud

MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000  # a realistic host epoch stamp


def make_cloud(k, n=1000, period_ms=100, seed=0, shuffle=False):
    """Frame k covers [T0 + k*period, +period); point i at i*period/n; x holds the point's index."""
    rng = np.random.default_rng(seed + k)
    off = (np.arange(n, dtype=np.int64) * period_ms * MS) // n
    if shuffle:  # per-point order need not be time order
        off = rng.permutation(off)
    idx = k * n + (off * n) // (period_ms * MS)
    xyz = np.stack([idx.astype(np.float32), rng.random(n, dtype=np.float32), np.ones(n, np.float32)], 1)
    return PointCloud(
        header=Header(stamp_ns=T0 + k * period_ms * MS, frame_id="livox", seq=k),
        device_stamp_ns=5_000 + k * period_ms * MS,
        period_ns=period_ms * MS,
        xyz=xyz,
        reflectivity=(idx % 251).astype(np.uint8),
        tag=np.zeros(n, np.uint8),
        t_offset_ns=off.astype(np.uint32),
        packets=10,
    )


def expected_indices(center, w, n=1000, period_ms=100, frames=range(10)):
    t = np.concatenate([T0 + k * period_ms * MS + (np.arange(n) * period_ms * MS) // n for k in frames])
    idx = np.concatenate([k * n + np.arange(n) for k in frames])
    return idx[(t >= center - w) & (t <= center + w)]


@pytest.mark.parametrize("shuffle", [False, True])
def test_cut_across_two_frames(shuffle):
    clouds = [make_cloud(k, shuffle=shuffle) for k in range(3)]
    center, w = T0 + 100 * MS + 7 * MS, 20 * MS  # 87 ms .. 127 ms: spans frames 0 and 1
    cloud, n = cut_window(clouds, center, w, seq=4)
    assert n == 2
    got = np.sort(cloud.xyz[:, 0].astype(np.int64))
    np.testing.assert_array_equal(got, expected_indices(center, w, frames=range(3)))
    times = cloud.point_times_ns()
    assert times.min() >= center - w and times.max() <= center + w
    assert cloud.header.stamp_ns == center - w and cloud.header.seq == 4
    # Every point kept its exact host time: index i of frame k was at T0 + k*100 ms + (i%1000)*100 us.
    idx = cloud.xyz[:, 0].astype(np.int64)
    np.testing.assert_array_equal(times, T0 + (idx // 1000) * 100 * MS + (idx % 1000) * 100_000)
    np.testing.assert_array_equal(cloud.reflectivity, (idx % 251).astype(np.uint8))
    assert cloud.device_stamp_ns - cloud.header.stamp_ns == clouds[0].device_stamp_ns - clouds[0].header.stamp_ns


def test_window_edges_are_inclusive():
    clouds = [make_cloud(0)]
    center, w = T0 + 50 * MS, 100_000  # exactly points 499, 500, 501
    cloud, _ = cut_window(clouds, center, w)
    assert sorted(cloud.xyz[:, 0].astype(int)) == [499, 500, 501]


def test_sync_waits_for_coverage_then_emits():
    ws = WindowSync(half_width_ns=30 * MS)
    assert ws.add_cloud(make_cloud(0)) == []
    stamp = T0 + 85 * MS  # needs points up to 115 ms: frame 1 must arrive first
    assert ws.add_image(stamp, "img") == []
    assert ws.pending() == 1
    out = ws.add_cloud(make_cloud(1))
    assert len(out) == 1
    m = out[0]
    assert m.image == "img" and m.n_clouds == 2 and m.complete
    np.testing.assert_array_equal(np.sort(m.cloud.xyz[:, 0].astype(np.int64)),
                                  expected_indices(stamp, 30 * MS, frames=range(2)))
    # A late image whose window is already covered is answered at once.
    out = ws.add_image(T0 + 40 * MS, "late")
    assert [o.image for o in out] == ["late"] and out[0].n_clouds == 1


def test_incomplete_and_stale_and_empty_are_counted():
    ws = WindowSync(half_width_ns=30 * MS, max_clouds=2)
    ws.add_cloud(make_cloud(5))
    out = ws.add_image(T0 + 510 * MS, "early-edge")  # window starts before the first frame held
    assert len(out) == 1 and not out[0].complete
    assert ws.counters["incomplete"] == 1
    ws.add_cloud(make_cloud(6))
    ws.add_cloud(make_cloud(7))  # frame 5 falls out (max_clouds=2)
    assert ws.add_image(T0 + 500 * MS, "stale") == []
    assert ws.counters["unmatched_stale"] == 1
    # A frame with no points in the window: the image gets nothing, and that is counted.
    empty = PointCloud.empty(Header(stamp_ns=T0 + 800 * MS, frame_id="livox"), period_ns=100 * MS)
    ws.add_cloud(empty)
    assert ws.add_image(T0 + 850 * MS, "void") == []
    assert ws.counters["unmatched_empty"] == 1


def test_pending_is_bounded():
    ws = WindowSync(half_width_ns=10 * MS, max_pending=3)
    for i in range(5):
        ws.add_image(T0 + i * MS, i)
    assert ws.pending() == 3 and ws.counters["unmatched_overflow"] == 2
    out = ws.add_cloud(make_cloud(0))
    assert [o.image for o in out] == [2, 3, 4]


def test_bad_input_is_named_and_state_kept():
    ws = WindowSync(half_width_ns=10 * MS)
    ws.add_cloud(make_cloud(3))
    with pytest.raises(WindowInputError, match="older than the newest"):
        ws.add_cloud(make_cloud(1))
    with pytest.raises(WindowInputError, match="must be an int"):
        ws.add_image(1.5e18)
    assert ws.counters["clouds_out_of_order"] == 1
    assert len(ws.add_image(T0 + 350 * MS, "ok")) == 1


def test_random_windows_match_brute_force():
    rng = np.random.default_rng(7)
    clouds = [make_cloud(k, n=500, shuffle=True, seed=3) for k in range(6)]
    for _ in range(50):
        center = int(T0 + rng.uniform(0, 600) * MS)
        w = int(rng.uniform(0.1, 80) * MS)
        cloud, _ = cut_window(clouds, center, w)
        allt = np.concatenate([c.point_times_ns() for c in clouds])
        assert len(cloud) == int(((allt >= center - w) & (allt <= center + w)).sum())
