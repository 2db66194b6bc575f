"""Sub-commands of the fusion service for the ``cabbage`` CLI (imported lazily by shared.cli).

Nothing heavy is imported here: the bench module (numpy, OpenCV) loads when the command runs.
"""

from __future__ import annotations


def _bench(args) -> int:
    from services.fusion.bench import run_bench

    return run_bench(args)


def register_bench(bench_subparsers) -> None:
    """``cabbage bench fusion``: accuracy on the paper's 20 targets and speed, paper vs robust."""
    p = bench_subparsers.add_parser(
        "fusion", help="fusion accuracy on the paper's 20 ranging targets and speed (10k points x 20 boxes), "
                       "paper vs robust side by side")
    p.add_argument("--scene", choices=("synthetic", "sim"), default="synthetic", help="ranging scene source")
    p.add_argument("--baselines", type=float, nargs="+", default=[0.0, 0.08], help="camera-LiDAR baselines, m")
    p.add_argument("--frames", type=int, nargs="+", default=[1, 10], help="frames accumulated (0.1 s each)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--points", type=int, default=10_000, help="points per frame in the speed run")
    p.add_argument("--boxes", type=int, default=20, help="boxes per frame in the speed run")
    p.add_argument("--repeats", type=int, default=300, help="timed frames in the speed run")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--accuracy-only", action="store_true", help="skip the speed run")
    g.add_argument("--speed-only", action="store_true", help="skip the accuracy run")
    p.set_defaults(func=_bench)
