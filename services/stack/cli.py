"""``cabbage up``, ``cabbage demo``, ``cabbage bench stack`` and ``cabbage bench soak``."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.stack.launcher import REPO
from shared.argtypes import seconds, seconds_or_zero

DEFAULT_COMPOSE = REPO / "docker-compose.yml"


def restarts(text: str) -> int:
    """A count of restarts, or -1 for never give up (argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < -1:
        raise argparse.ArgumentTypeError(f"{value}: give 0 or more restarts, or -1 for never give up")
    return value


def _up_args(p: argparse.ArgumentParser, default_profile: str | None = None) -> None:
    p.add_argument("--compose", type=Path, default=DEFAULT_COMPOSE, help="compose file (default: the repo's)")
    p.add_argument("--profile", action="append", default=[],
                   help="compose profile to enable, repeatable: robot (camera + Livox), sim (the simulator), gpu "
                        + (f"(default: {default_profile})" if default_profile else
                           "(default: none, i.e. only the services without a profile: router and detector)"))
    p.add_argument("--only", help="comma-separated services to run (default: all of the active profiles)")
    p.add_argument("--free-ports", action="store_true",
                   help="move every endpoint port to a free one (run beside another stack)")
    p.add_argument("--logs", type=Path, help="also write each service's log to DIR/<service>.log")
    p.add_argument("--env", action="append", default=[], metavar="[SERVICE:]KEY=VALUE",
                   help="override a setting for one service (or all, without SERVICE:); repeatable")
    p.add_argument("--scale", action="append", default=[], metavar="SERVICE=N",
                   help="run N processes of a service, as docker compose --scale (0: none); only one whose "
                        "processes name themselves (CABBAGE_INSTANCE=auto: the detector, whose replicas share "
                        "the frames); repeatable")


def _cmd_up(args: argparse.Namespace) -> int:
    from services.stack.run import run_up

    return run_up(args)


def _cmd_demo(args: argparse.Namespace) -> int:
    from services.stack.demo import run_demo

    return run_demo(args)


def _cmd_doctor(args: argparse.Namespace) -> int:
    from services.stack.doctor import run_doctor

    return run_doctor(args)


def _cmd_bench_stack(args: argparse.Namespace) -> int:
    from services.stack.demo import run_bench_stack

    return run_bench_stack(args)


def register_cli(sub) -> None:
    p = sub.add_parser("up", help="run the robot stack (docker-compose.yml) as local processes, no Docker",
                       description="Runs the services of docker-compose.yml as local processes with the same "
                                   "commands and settings, logs prefixed per service; Ctrl-C stops them all. "
                                   "As Compose does, ${VAR} in the file takes its value from the environment, "
                                   "else from the .env file beside it, else the file's default.")
    _up_args(p)
    p.add_argument("--duration", type=seconds, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--no-restart", action="store_true", help="do not restart a service that exits")
    p.add_argument("--max-restarts", type=restarts, default=5, metavar="N",
                   help="give up on a service after N failed restarts in a row, each within 30 s of its start "
                        "(-1: never; default: %(default)s); cabbage up then exits non-zero")
    p.set_defaults(func=_cmd_up)

    d = sub.add_parser("demo", help="the whole stack on the simulator; prints positions against ground truth",
                       description="Runs `cabbage up --profile sim` for a set time while listening to the "
                                   "results, then prints each plant's position against the simulator's ground "
                                   "truth, detection counts, rates and latencies.")
    _up_args(d, "sim")
    d.add_argument("--duration", type=seconds, default=30.0, help="seconds of stack run time (default 30)")
    d.add_argument("--warmup", type=seconds_or_zero, default=5.0, help="seconds ignored at the start (default 5)")
    d.add_argument("--quiet", action="store_true", help="do not echo the services' logs")
    d.set_defaults(func=_cmd_demo, demo=True)

    k = sub.add_parser("doctor", help="check this machine before `docker compose up` or `cabbage up`",
                       description="Checks, in seconds and without starting anything, what the stack of the "
                                   "given profiles needs here: the packages, the detector's weights, fusion's "
                                   "calibration files, the certificates and their dates, whether this user's "
                                   "processes may lock shared memory (for cabbage up), the UDP receive "
                                   "buffer for the Livox, the camera's device node (CABBAGE_CAMERA_DEVICE, from "
                                   "the shell or the .env beside the compose file), the router's ports and the "
                                   "Livox discovery port, the Docker engine and Compose (and the NVIDIA runtime "
                                   "for the gpu profile: give it beside the robot's, --profile robot --profile "
                                   "gpu, as to docker compose). Each check says what it found and the fix. Exit "
                                   "status 1 when one fails.")
    k.add_argument("--compose", type=Path, default=DEFAULT_COMPOSE, help="compose file (default: the repo's)")
    k.add_argument("--profile", action="append", default=[],
                   help="compose profile, repeatable: robot, sim, gpu (default: robot)")
    k.add_argument("--no-docker", action="store_true",
                   help="for `cabbage up` without Docker: skip the engine's checks (the certificates then only warn)")
    k.set_defaults(func=_cmd_doctor)


def register_bench(bench_sub) -> None:
    b = bench_sub.add_parser("stack", help="end-to-end latency histogram and CPU per service at 10 Hz (simulator)")
    _up_args(b, "sim")
    b.add_argument("--duration", type=seconds, default=30.0, help="measured seconds (default 30)")
    b.add_argument("--warmup", type=seconds_or_zero, default=8.0, help="seconds ignored at the start (default 8)")
    b.add_argument("--quiet", action="store_true", default=True, help=argparse.SUPPRESS)
    b.set_defaults(func=_cmd_bench_stack)

    from services.stack.soak import register as register_soak

    register_soak(bench_sub, _up_args)
