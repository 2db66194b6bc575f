"""Benchmarks (off by default: ``pytest -m bench tests/lidar``); the figures come from
``cabbage bench lidar``, these only hold the targets."""

import pytest

from services.lidar.bench import bench_clock, bench_stream, bench_throughput


@pytest.mark.bench
def test_decode_and_assembly_at_least_one_million_points_per_s():
    r = bench_throughput(5_000, 3)
    assert r["pipeline_points_per_cpu_s"] >= 1_000_000, r


@pytest.mark.bench
def test_clock_p99_and_cost():
    for name, r in bench_clock(20.0).items():
        assert r["converted_err_us_p99"] <= 200.0, (name, r)
        assert r["cpu_us_per_packet"] <= 2.0, (name, r)


@pytest.mark.bench
@pytest.mark.slow
def test_sustained_stream_without_loss():
    r = bench_stream(12.0)
    assert r["packets_lost"] == 0 and r["packets_in_frames"] >= 0.99 * r["packets_sent"], r
