"""``python -m shared.healthcheck SERVICE``: exit 0 when that service answers its status query.

What the compose healthchecks run inside each container. It opens a short-lived *client* session
(never listening, so it cannot collide with the service's own endpoints), asks
``keys.status(robot, SERVICE, instance)`` and checks that a valid ``Status`` of that service comes
back within ``--timeout``, and that none of its worker threads has died (``thread_errors`` > 0: the
service is going down and a restart is due, so the container must not be reported healthy). Robot, instance and endpoints come from the container's ``CABBAGE_*``
environment, like the service's own settings; ``--connect`` overrides the endpoint (the router's
container has no router to connect to but itself).
"""

from __future__ import annotations

import argparse
import sys

from shared import keys
from shared.bus import BusError, ZenohBus
from shared.schemas import Status
from shared.settings import ServiceSettings


def check(service: str, settings: ServiceSettings, timeout: float = 2.0) -> tuple[bool, str]:
    """(healthy, one line saying why) for ``service`` of ``settings.robot``/``settings.instance``."""
    key = keys.status(settings.robot, service, settings.instance)
    try:
        with ZenohBus.open(settings) as bus:
            replies = bus.get(key, Status, timeout)
    except BusError as exc:
        return False, f"{key}: {exc}"
    for _, st in replies:
        if st.service == service and st.instance == settings.instance:
            return verdict(key, st)
    return False, f"{key}: no status answer within {timeout} s"


def verdict(key: str, st: Status) -> tuple[bool, str]:
    """(healthy, why) from a service's answer: healthy unless a worker thread has died."""
    errors = st.counters.get("thread_errors", 0)
    line = f"{key}: up {st.uptime_s:.0f} s, pid {st.pid}, thread_errors={errors}"
    if not errors:
        return True, line
    died = st.info.get("failed_workers") or {}
    return False, line + "".join(f"; worker {n} died: {why}" for n, why in died.items())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m shared.healthcheck", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("service", help="service name, as in its keys (lidar, camera, sync, ...)")
    p.add_argument("--instance", help="instance (default: CABBAGE_INSTANCE, else 0)")
    p.add_argument("--connect", action="append", help="endpoint to ask through (default: CABBAGE_ZENOH_CONNECT)")
    p.add_argument("--timeout", type=float, default=2.0,
                   help="seconds to wait for the router, then as long for the answer (default: %(default)s)")
    args = p.parse_args(argv)
    # the router not up is an answer too: said within the check's time, before compose's own
    # timeout kills the check (a service waits a minute for its router; a check must not)
    over = {"zenoh_mode": "client", "zenoh_listen": [], "zenoh_config": None, "zenoh_open_timeout_s": args.timeout}
    if args.instance:
        over["instance"] = args.instance
    if args.connect:
        over["zenoh_connect"] = args.connect
    settings = ServiceSettings(**over)
    if not settings.zenoh_connect:
        print("healthcheck: no endpoint: set CABBAGE_ZENOH_CONNECT or give --connect", file=sys.stderr)
        return 2
    ok, line = check(args.service, settings, args.timeout)
    print(("healthy: " if ok else "unhealthy: ") + line)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
