"""``cabbage farm``: the farm server (imported lazily by shared.cli)."""

from __future__ import annotations

from shared.argtypes import seconds


def _farm(args) -> int:
    from services.farm.service import FarmOptions, run

    opts = FarmOptions(connect=args.connect or [], config=args.config, ca=args.ca, cert=args.cert, key=args.key,
                       db=args.db, retry_max_s=args.retry_max, wait=args.wait)
    return run(opts, duration=args.duration, live=not args.no_live, refresh_s=args.refresh)


def register_cli(subparsers) -> None:
    """``cabbage farm --connect tls/HOST:PORT --ca ca.pem --cert farm.pem --key farm.key``."""
    p = subparsers.add_parser(
        "farm", help="farm server: store every robot's objects in SQLite, live summary",
        description="Connect to each robot's router (over TLS with the farm's certificate: deploy/README.md), "
                    "subscribe to cabbage/*/fusion/**, store every object in SQLite and show a live table per "
                    "robot camera. A robot that does not answer is retried while the others are filed.")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="robot router endpoint, e.g. tls/robot1.local:7448 (repeatable; the farm keeps "
                        "filing from those it reaches while it retries the others)")
    p.add_argument("--config", help="Zenoh JSON5 config (deploy/zenoh/farm.json5); the options below override it")
    p.add_argument("--ca", help="CA certificate the robot routers are signed by (PEM)")
    p.add_argument("--cert", help="the farm's certificate (PEM, CN cabbage-farm)")
    p.add_argument("--key", help="the farm's private key (PEM)")
    p.add_argument("--db", default="farm.sqlite",
                   help="SQLite file (created if missing, appended to; default: %(default)s)")
    p.add_argument("--duration", type=seconds, default=None, help="stop after this many seconds (default: run until Ctrl-C)")
    p.add_argument("--no-live", action="store_true", help="log a line per refresh instead of the live table")
    p.add_argument("--refresh", type=seconds, default=1.0,
                   help="seconds between summary refreshes (default: %(default)s)")
    p.add_argument("--retry-max", type=seconds, default=30.0, metavar="SECONDS",
                   help="a robot router not reached is tried again in the background, the wait doubling from "
                        "1 s up to this (default: %(default)s)")
    p.add_argument("--wait", action="store_true",
                   help="when no robot router answers at start, keep trying them all (a farm server started "
                        "before its robots); without it the farm exits with status 3, naming each endpoint's error")
    p.set_defaults(func=_farm)
