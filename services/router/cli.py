"""``cabbage router`` and the argument handling shared with ``python -m services.router``.

``--config`` here is the Zenoh JSON5 file (what a router is configured by); the runner's YAML
settings file is ``--settings``. Both end in :func:`shared.service.run_main`.
"""

from __future__ import annotations

import argparse
import errno
import os
import re
import socket
import sys
import tempfile
import textwrap

DESCRIPTION = "The robot's Zenoh router (router mode, from a JSON5 file)."
# bus settings the router does not read: its session is opened from the checked JSON5 file
IGNORED = ("zenoh_mode", "zenoh_connect", "zenoh_config", "zenoh_multicast", "zenoh_shm", "zenoh_open_timeout_s")


class _HelpWithSettings(argparse.Action):
    """``-h``: the usage and options, then every runner setting; the settings class is imported only
    here, so that ``cabbage --help`` does not load the router."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from services.router.service import RouterSettings
        from shared.settings import describe

        parser.formatter_class = argparse.RawDescriptionHelpFormatter
        ignored = ", ".join("CABBAGE_" + f.upper() for f in IGNORED)
        note = textwrap.fill(f"The router's mode, connect endpoints, scouting and shared memory come from its JSON5 "
                             f"file: {ignored} do not apply to it; CABBAGE_ZENOH_LISTEN replaces the file's "
                             "listen endpoints.", 100)
        parser.epilog = (f"{note}\n\nsettings (environment variables, or keys of the --settings YAML file):\n"
                         + describe(RouterSettings, exclude=IGNORED))
        parser.print_help()
        parser.exit()


def busy_listen_endpoints(endpoints: list[str]) -> list[str]:
    """The tcp/ and tls/ endpoints whose address another process already listens on. Checked before
    the session opens: Zenoh's own refusal names a temporary file and no way out."""
    busy = []
    for ep in endpoints:
        m = re.match(r"^(?:tcp|tls)/\[?([^\]]+?)\]?:(\d+)$", re.split(r"[?#]", str(ep))[0])
        if not m or m.group(2) == "0":
            continue
        host, port = m.group(1), int(m.group(2))
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as Zenoh's listener: TIME_WAIT is no owner
            try:
                s.bind((host, port))
            except OSError as exc:  # an unresolvable or foreign address is left to Zenoh to report
                if exc.errno == errno.EADDRINUSE:
                    busy.append(str(ep))
    return busy


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=DESCRIPTION, add_help=False)
    _add_args(p)
    return p


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("-h", "--help", action=_HelpWithSettings, help="show this help message and exit")
    p.add_argument("--config", help="Zenoh JSON5 config of the router (default: CABBAGE_ROUTER_CONFIG, "
                                    "else deploy/zenoh/router.json5); CABBAGE_ZENOH_LISTEN and "
                                    "CABBAGE_TLS_DIR override its endpoints and certificate paths")
    p.add_argument("--settings", help="YAML settings file of the runner (robot, instance, log level)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override one setting (repeatable)")


def _run_args(args: argparse.Namespace) -> int:
    import json

    import zenoh
    from pydantic import ValidationError

    from services.router.service import RouterConfigError, RouterSettings, load_router_config, main
    from shared.service import run_main
    from shared.settings import ConfigFileError, load

    overrides = {}
    for item in args.set:
        field, sep, value = item.partition("=")
        if not sep:
            print(f"router: --set {item!r}: expected FIELD=VALUE", file=sys.stderr)
            return 2
        overrides[field] = value
    if args.config:
        overrides["router_config"] = args.config
    try:
        settings = load(RouterSettings, args.settings, **overrides)
        conf = load_router_config(settings.router_config, settings.zenoh_listen, settings.tls_dir)
        eps = json.loads(conf.get_json("listen/endpoints"))
        busy = busy_listen_endpoints(eps.get("router") or [] if isinstance(eps, dict) else eps)
        if busy:
            raise RouterConfigError(settings.router_config, f"cannot listen on {', '.join(busy)}: the address "
                                    "is in use (another router or stack runs on this host: stop it, or start "
                                    "this one with other endpoints, e.g. `cabbage up --free-ports`)")
    except (ConfigFileError, ValidationError, RouterConfigError) as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    # The runner opens its session from a file: hand it the checked config with the overrides in,
    # in a private temporary directory removed at exit (our config holds paths and rules; a
    # password, were one configured, would be copied into it too).
    with tempfile.TemporaryDirectory(prefix="cabbage-router-") as tmp:
        effective = os.path.join(tmp, "router.json")
        with open(effective, "w") as f:
            f.write(str(conf))
        argv = [*(["--config", args.settings] if args.settings else []),
                *(a for k, v in overrides.items() for a in ("--set", f"{k}={v}")),
                "--set", f"zenoh_config={effective}"]
        # Zenoh's own log (links, refused TLS handshakes, ACL denials) goes to stderr at warn.
        zenoh.init_log_from_env_or("warn")
        return run_main("router", RouterSettings, main, argv=argv, description=__doc__)


def run(argv: list[str] | None = None) -> int:
    """Entry of ``python -m services.router``."""
    return _run_args(_parser("python -m services.router").parse_args(argv))


def register_cli(subparsers) -> None:
    """``cabbage router``."""
    p = subparsers.add_parser("router", help="run the robot's Zenoh router (router mode, TLS + access control)",
                              description=DESCRIPTION, add_help=False)
    _add_args(p)
    p.set_defaults(func=_run_args)


def _bench(args) -> int:
    from services.router.bench import run_bench

    return run_bench(args)


def register_bench(bench_subparsers) -> None:
    """``cabbage bench router``."""
    p = bench_subparsers.add_parser("router", help="latency through the router: plain tcp vs the farm's mTLS + ACL; "
                                                   "farm store rate")
    p.add_argument("--count", type=int, default=500, help="messages per run")
    p.add_argument("--rate", type=float, default=50.0, help="messages per second")
    p.add_argument("--store-repeat", type=int, default=300, help="messages filed in the store benchmark")
    p.add_argument("--health-repeat", type=int, default=7, help="healthchecks timed")
    p.set_defaults(func=_bench)
