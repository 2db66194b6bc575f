"""``cabbage router`` and the argument handling shared with ``python -m services.router``.

``--config`` here is the Zenoh JSON5 file (what a router is configured by); the runner's YAML
settings file is ``--settings``. Both end in :func:`shared.service.run_main`.
"""

from __future__ import annotations

import argparse
import os
import sys


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="The robot's Zenoh router (router mode, from a JSON5 file).")
    _add_args(p)
    return p


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="Zenoh JSON5 config of the router (default: CABBAGE_ZENOH_CONFIG, "
                                    "else deploy/zenoh/router.json5)")
    p.add_argument("--settings", help="YAML settings file of the runner (robot, instance, log level)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override one setting")


def _run_args(args: argparse.Namespace) -> int:
    from services.router.service import DEFAULT_CONFIG, RouterConfigError, RouterSettings, check_router_config, main
    from shared.service import run_main

    config = args.config or os.environ.get("CABBAGE_ZENOH_CONFIG") or DEFAULT_CONFIG
    try:
        check_router_config(config)
    except RouterConfigError as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    argv = ["--set", f"zenoh_config={config}"]
    if args.settings:
        argv += ["--config", args.settings]
    for item in args.set:
        argv += ["--set", item]
    import zenoh

    # Zenoh's own log (links opened, TLS handshakes refused, ACL denials) goes to stderr at warn.
    zenoh.init_log_from_env_or("warn")
    return run_main("router", RouterSettings, main, argv=argv, description=__doc__)


def run(argv: list[str] | None = None) -> int:
    """Entry of ``python -m services.router``."""
    return _run_args(_parser("python -m services.router").parse_args(argv))


def register_cli(subparsers) -> None:
    """``cabbage router``."""
    if "router" in subparsers.choices:  # already added (see services/farm/cli.py)
        return
    p = subparsers.add_parser("router", help="run the robot's Zenoh router (router mode, TLS + access control)")
    _add_args(p)
    p.set_defaults(func=_run_args)
