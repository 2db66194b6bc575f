"""Sub-commands of the camera service for the ``cabbage`` CLI (imported lazily by shared.cli)."""

from __future__ import annotations


def _bench(args) -> int:
    from services.camera.bench import run_bench

    return run_bench(args)


def register_bench(bench_subparsers) -> None:
    """``cabbage bench camera``."""
    p = bench_subparsers.add_parser("camera", help="JPEG/raw encode cost and capture-to-publish latency, 1624x1240")
    p.add_argument("--repeat", "--repeats", type=int, default=15, help="encodes per encoding (the median is reported)")
    p.add_argument("--seconds", type=float, default=5.0, help="seconds per latency run (0: skip the latency runs)")
    p.add_argument("--fps", type=float, default=10.0, help="replay rate of the latency runs")
    p.set_defaults(func=_bench)
