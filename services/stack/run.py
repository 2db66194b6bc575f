"""Glue between the CLI and the launcher: build the local graph, run it, stop it cleanly."""

from __future__ import annotations

import logging
import signal
import threading
import time

from services.stack.graph import GraphError, compose_hosts, compose_ports, load_graph, localise, scale
from services.stack.launcher import Launcher
from shared.signals import SignalWatch

# What ends `cabbage up` (and the demo and benches) cleanly: Ctrl-C, `kill`/systemd's SIGTERM, and
# the hang-up of the terminal or ssh session it was started from, which would otherwise kill the
# launcher outright and leave the services to their parent-death signal alone (no grace, no SIGKILL).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)

log = logging.getLogger("cabbage.up")


def local_graph(args, profiles: list[str]):
    """The compose graph as local nodes; with ``--free-ports`` every endpoint port is moved.

    Without the router's certificates (deploy/certs, made by deploy/make-certs.sh) the farm's TLS
    door stays closed: the router listens on plain TCP for the robot's services only.
    """
    import os

    from shared.testing import free_port

    only = [s.strip() for s in args.only.split(",")] if getattr(args, "only", None) else None
    env = dict(os.environ)
    certs = args.compose.parent / "deploy" / "certs" / "ca.pem"
    if "CABBAGE_ROUTER_LISTEN" not in env and "CABBAGE_TLS_DIR" not in env and not certs.exists():
        env["CABBAGE_ROUTER_LISTEN"] = "tcp/0.0.0.0:7447"
        log.info("no %s: the router's TLS door for the farm stays closed (deploy/make-certs.sh makes them)", certs)
    if getattr(args, "free_ports", False) and "CABBAGE_MID40_PORT" not in env:
        import socket

        # the virtual Mid-40's UDP command port is not a Zenoh endpoint, so the port map below does
        # not see it: without this a second sim stack's lidar handshakes with the first one's sensor
        env["CABBAGE_MID40_PORT"] = str(free_port(socket.SOCK_DGRAM))
    nodes = load_graph(args.compose, profiles, only, env=env)
    for item in getattr(args, "env", None) or []:
        head, sep, value = item.partition("=")
        target, _, key = head.rpartition(":")
        if not sep or not key:
            raise GraphError(f"--env {item!r}: expected [SERVICE:]KEY=VALUE")
        hit = [n for n in nodes if not target or n.name == target]
        if not hit:
            raise GraphError(f"--env {item!r}: no service {target!r} in the active profiles")
        for n in hit:
            n.env[key] = value
    nodes = scale(nodes, getattr(args, "scale", None) or [])
    port_map = {p: free_port() for p in compose_ports(nodes)} if getattr(args, "free_ports", False) else {}
    return localise(nodes, compose_hosts(args.compose), port_map), port_map


def check_log_dir(path) -> None:
    """``--logs DIR`` made now; a GraphError names it and the reason (a file of that name, no
    permission)."""
    if path is not None:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise GraphError(f"--logs {path}: cannot make that folder ({exc.strerror or exc})") from exc


def run_up(args) -> int:
    """``cabbage up``: 0 when every service ended well, 1 when one ended in failure (the log says
    which and why), 2 when the graph cannot be built."""
    try:
        nodes, port_map = local_graph(args, args.profile)
        check_log_dir(args.logs)
    except GraphError as exc:
        log.error("%s", exc)
        return 2
    if not nodes:
        log.error("no service to run with profiles %s", args.profile or "(none)")
        return 2
    if port_map:
        log.info("ports moved: %s", ", ".join(f"{a}->{b}" for a, b in sorted(port_map.items())))
    stop = threading.Event()
    launcher = Launcher(nodes, restart=not args.no_restart, log_dir=args.logs,
                        max_restarts=None if args.max_restarts < 0 else args.max_restarts)
    with SignalWatch.stopping(stop, STOP_SIGNALS, restore=False):  # the process ends after it
        launcher.start()
        t0 = time.monotonic()
        try:
            while not stop.wait(0.2):
                if args.duration is not None and time.monotonic() - t0 >= args.duration:
                    break
                if launcher.finished():
                    log.error("every service has ended and none is due to restart: nothing left to run")
                    break
        finally:
            launcher.stop()
    failed = launcher.failures()
    for name, why in failed.items():
        log.error("%s %s", name, why)
    if failed:
        log.error("%d of %d services ended in failure: %s", len(failed), len(nodes), ", ".join(failed))
        return 1
    return 0
