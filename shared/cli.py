"""``cabbage``: one command in front of every tool and service.

Service packages add their own sub-commands: a module ``services/<name>/cli.py`` may define
``register_cli(subparsers)`` (top-level commands, e.g. ``cabbage train``) and
``register_bench(bench_subparsers)`` (``cabbage bench <name>``). Each parser sets
``func=callable(args) -> int``. Those modules must import heavy things (torch, cv2) inside the
command functions, so ``cabbage --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

SERVICE_CLI_MODULES = (
    "services.lidar.cli",
    "services.sim.cli",
    "services.camera.cli",
    "services.sync.cli",
    "services.detector.cli",
    "services.detector.service_cli",
    "services.fusion.cli",
    "services.calib.cli",
    "services.farm.cli",
    "services.router.cli",
    "services.stack.cli",
)


def _cmd_status(args: argparse.Namespace) -> int:
    from shared.status_cmd import run_status

    return run_status(args)


def _cmd_bench_bus(args: argparse.Namespace) -> int:
    from shared.bench_bus import run_bench

    return run_bench(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cabbage",
        description="Perception stack for cabbage field robots: camera + Livox Mid-40, SCEW-YOLOv8, "
                    "LiDAR fusion, over Zenoh.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("status", help="find every live service and print its status table")
    p.add_argument("--robot", default="*", help="robot name (default: every robot)")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for answers")
    p.add_argument("--json", action="store_true", help="print raw JSON instead of a table")
    p.set_defaults(func=_cmd_status)

    bench = sub.add_parser("bench", help="benchmarks (bus, lidar, sync, detector, fusion, ...)")
    bench_sub = bench.add_subparsers(dest="bench", metavar="WHAT")
    b = bench_sub.add_parser("bus", help="codec cost and publish-to-receive latency between two processes")
    b.add_argument("--count", type=int, default=300, help="messages per latency run")
    b.add_argument("--rate", type=float, default=100.0, help="messages per second in latency runs")
    b.set_defaults(func=_cmd_bench_bus)

    for mod_name in SERVICE_CLI_MODULES:
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as exc:
            if exc.name and mod_name.startswith(exc.name):
                continue  # that service has no CLI (yet)
            raise
        if hasattr(mod, "register_cli"):
            mod.register_cli(sub)
        if hasattr(mod, "register_bench"):
            mod.register_bench(bench_sub)
    bench.set_defaults(func=lambda a: (bench.print_help(), 2)[1])
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    rc = args.func(args)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
