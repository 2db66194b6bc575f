"""``cabbage bench lidar``: decode + assembly throughput, clock accuracy, a sustained live stream.

Every figure is measured here, side by side in one run:

1. decode + frame assembly in points/s on one core (the process pinned to one CPU), median of
   repeats, against a per-point ``struct`` decoder as the baseline;
2. clock conversion: cost per packet, and |converted - true| p50/p99 after 10 s on simulated
   clocks (+-100 ppm, exponential delays, 20-50 ms spikes, 5 % loss) against stamping on receipt;
3. a sustained stream: the virtual Mid-40 at the real rate (1,000 packets/s) into the real service
   process (``python -m services.lidar``) over UDP, its frames read back over Zenoh: packets lost,
   the service's CPU share (from /proc), and its converted stamps against the virtual sensor's truth.
"""

from __future__ import annotations

import json
import os
import socket
import statistics
import struct
import subprocess
import sys
import time

import numpy as np

from . import protocol as p
from .clock import MinDelayClock
from .pipeline import LidarPipeline
from .virtual import GroundAndBoxes, VirtualConfig, VirtualMid40, rosette_directions


def _packets(n: int, seed: int = 0) -> list[bytes]:
    """Realistic packets: the rosette over the default scene, with its no-returns."""
    scene = GroundAndBoxes(seed=seed)
    t = np.arange(n * 100) * 1e-5
    dirs = rosette_directions(t)
    r, refl = scene.cast(dirs, (t * 1e9).astype(np.int64))
    ok = np.isfinite(r)
    xyz = np.where(ok[:, None], np.round(dirs * np.where(ok, r, 0)[:, None] * 1000), 0).astype(np.int32)
    pts = p.cartesian_points(xyz, refl)
    return [p.encode_packet(pts[i * 100:(i + 1) * 100], 5_000_000_000 + i * 1_000_000) for i in range(n)]


def _naive_frames(datagrams: list[bytes], hosts: list[int], period_ns: int) -> int:
    """Baseline: a per-point struct decoder filling Python lists, converted once per frame."""
    unpack = struct.Struct("<iiiB").iter_unpack
    xs: list = []
    frames = 0
    start = None
    for raw, h in zip(datagrams, hosts):
        if start is None:
            start = h - h % period_ns
        if h >= start + period_ns:
            np.asarray(xs, dtype=np.float32) * 1e-3
            xs = []
            frames += 1
            start += period_ns
        for x, y, z, r in unpack(raw[18:]):
            if x or y or z:
                xs.append((x, y, z, r))
    return frames


def _median_rate(fn, points: int, repeats: int) -> tuple[float, float]:
    """(items per wall second, items per CPU second of this thread), medians of ``repeats``.

    On a shared machine the wall figure includes time the scheduler gave to other processes;
    the CPU figure is what one core does while it is ours."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return points / statistics.median(wall), points / statistics.median(cpu)


def bench_throughput(n_packets: int = 10_000, repeats: int = 5) -> dict:
    datagrams = _packets(n_packets)
    hosts = [1_765_000_000_000_000_000 + i * 1_000_000 + 1_000_000 for i in range(n_packets)]

    def ours():
        pipe = LidarPipeline()
        for raw, h in zip(datagrams, hosts):
            pipe.process(raw, h)
        pipe.flush()

    n_base = min(n_packets, 2_000)
    ours_wall, ours_cpu = _median_rate(ours, n_packets * 100, repeats)
    base_wall, base_cpu = _median_rate(lambda: _naive_frames(datagrams[:n_base], hosts[:n_base], 100_000_000),
                                       n_base * 100, repeats)

    def decode_only():
        for raw in datagrams:
            p.decode_packet(raw)

    _, dec_cpu = _median_rate(decode_only, n_packets * 100, repeats)
    return {
        "packets": n_packets,
        "pipeline_points_per_s_wall": round(ours_wall),
        "pipeline_points_per_cpu_s": round(ours_cpu),
        "decode_only_points_per_cpu_s": round(dec_cpu),
        "baseline_per_point_struct_points_per_cpu_s": round(base_cpu),
        "ratio_vs_baseline_cpu": round(ours_cpu / base_cpu, 1),
        "ratio_vs_baseline_wall": round(ours_wall / base_wall, 1),
        "pipeline_cpu_us_per_packet": round(1e8 / ours_cpu, 2),
    }


def _simulate(seed: int, skew_ppm: float, seconds: float = 30.0):
    rng = np.random.default_rng(seed)
    n = int(seconds * 1000)
    host0 = 1_765_000_000_000_000_000
    t = host0 + np.arange(n, dtype=np.int64) * 1_000_000
    d = 9_000_000_000 + ((t - host0) * (1 + skew_ppm * 1e-6)).astype(np.int64)
    delay = rng.exponential(0.5e6, n)
    spikes = rng.random(n) < 0.02
    delay[spikes] += rng.uniform(20e6, 50e6, spikes.sum())
    h = t + delay.astype(np.int64)
    keep = rng.random(n) >= 0.05
    return t[keep], d[keep], h[keep]


def bench_clock(seconds: float = 30.0) -> dict:
    out = {}
    for seed, skew in ((1, 100.0), (2, -100.0), (3, 0.0)):
        t, d, h = _simulate(seed, skew, seconds)
        dl, hl = d.tolist(), h.tolist()
        costs = []
        for _ in range(3):
            clock = MinDelayClock()
            convert = clock.convert
            c0 = time.thread_time()
            stamps = [convert(a, b) for a, b in zip(dl, hl)]
            costs.append((time.thread_time() - c0) / len(dl))
        conv = np.array(stamps, dtype=np.int64)
        cost = statistics.median(costs)
        after = (t - t[0]) >= 10_000_000_000
        err = np.abs(conv[after] - t[after]) / 1e3
        rec = np.abs(h[after] - t[after]) / 1e3
        out[f"skew_{skew:+.0f}ppm"] = {
            "cpu_us_per_packet": round(cost * 1e6, 2),
            "converted_err_us_p50": round(float(np.percentile(err, 50)), 2),
            "converted_err_us_p99": round(float(np.percentile(err, 99)), 2),
            "receipt_err_us_p50": round(float(np.percentile(rec, 50)), 1),
            "receipt_err_us_p99": round(float(np.percentile(rec, 99)), 1),
            "skew_estimate_ppm": round(clock.estimate().skew_ppm, 3),
        }
    return out


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_stream(seconds: float = 15.0, skew_ppm: float = 50.0) -> dict:
    """The virtual Mid-40 (this process) -> the service process over UDP -> frames over Zenoh."""
    import zenoh

    from shared import keys
    from shared.codec import decode
    from shared.schemas import PointCloud
    from shared.testing import free_port, peer_env

    disc = free_port(socket.SOCK_DGRAM)
    zport = free_port()
    env = peer_env(zport, CABBAGE_ROBOT="bench", CABBAGE_LIDAR="mid40", CABBAGE_DISCOVERY_PORT=str(disc),
                   CABBAGE_BIND_IP="127.0.0.1", CABBAGE_STATUS_PERIOD_S="60")
    proc = subprocess.Popen([sys.executable, "-m", "services.lidar"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    clouds: list[tuple[int, int, int, int, int]] = []
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{zport}"]')
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        vcfg = VirtualConfig(discovery_addr=("127.0.0.1", disc), broadcast_interval_s=0.2, clock_skew_ppm=skew_ppm)
        with VirtualMid40(vcfg) as dev, zenoh.open(conf) as session:
            def on_cloud(sample):
                c = decode(sample.payload.to_bytes(), str(sample.key_expr), str(sample.encoding), PointCloud)
                clouds.append((c.header.stamp_ns, c.device_stamp_ns, c.packets, c.packets_lost, len(c)))

            sub = session.declare_subscriber(keys.cloud("bench", "mid40"), on_cloud)
            deadline = time.monotonic() + 20
            while not clouds and time.monotonic() < deadline:
                time.sleep(0.05)
            if not clouds:
                raise RuntimeError("the service published no frame within 20 s")
            sent0 = dev.counters["packets_sent"]
            cpu0, wall0 = _proc_cpu_s(proc.pid), time.monotonic()
            n0 = len(clouds)
            time.sleep(seconds)
            cpu1, wall1 = _proc_cpu_s(proc.pid), time.monotonic()
            sent = dev.counters["packets_sent"] - sent0
            sub.undeclare()
            window = clouds[n0:]
            truth_err = [abs(s - dev.true_host_ns(d)) / 1e3 for s, d, *_ in window]
            warm = [e for (s, *_), e in zip(window, truth_err) if s - window[0][0] >= 10_000_000_000] or truth_err
            late = np.array(dev.send_lateness_ns, dtype=np.float64) / 1e3
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
    return {
        "seconds": seconds,
        "packets_sent": sent,
        "packets_in_frames": sum(c[2] for c in window),
        "packets_lost": sum(c[3] for c in window),
        "frames": len(window),
        "points_per_s": round(sum(c[4] for c in window) / seconds),
        "service_cpu_share_of_one_core": round((cpu1 - cpu0) / (wall1 - wall0), 3),
        "frame_stamp_err_us_p50_after_10s": round(float(np.percentile(warm, 50)), 1),
        "frame_stamp_err_us_p99_after_10s": round(float(np.percentile(warm, 99)), 1),
        # the virtual sensor's send latency after a packet's last point (Python wake-up + sendto):
        # its minimum is a constant offset no one-way estimator can see, so it shows up above
        "virtual_send_lateness_us_min": round(float(late.min()), 1) if late.size else None,
        "virtual_send_lateness_us_p50": round(float(np.percentile(late, 50)), 1) if late.size else None,
    }


def run(args) -> int:
    """Entry point of ``cabbage bench lidar``."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core for parts 1 and 2
    report = {"throughput": bench_throughput(args.packets, args.repeats), "clock": bench_clock()}
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    if not args.no_stream:
        report["stream"] = bench_stream(args.seconds)
    print(json.dumps(report, indent=2))
    return 0
