"""Sub-commands of the sync service for the ``cabbage`` CLI (imported lazily by shared.cli)."""

from __future__ import annotations


def _bench(args) -> int:
    from services.sync.bench import run_bench

    return run_bench(args)


def register_bench(bench_subparsers) -> None:
    """``cabbage bench sync``."""
    p = bench_subparsers.add_parser("sync", help="approximate-time policy: cost per message, 2/4 topics, queue 10/100")
    p.add_argument("--messages", type=int, default=20_000, help="messages per run")
    p.add_argument("--repeat", "--repeats", type=int, default=5, help="runs per configuration (the median is reported)")
    p.set_defaults(func=_bench)
