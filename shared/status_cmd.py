"""``cabbage status``: find live services by liveliness and print their status."""

from __future__ import annotations

import json
import os
import time

from shared import keys
from shared.bus import NoRouterError, ZenohBus, connect_endpoints
from shared.schemas import Status
from shared.settings import BusSettings, load


def collect(bus, robot: str = "*", timeout: float = 2.0) -> list[tuple[str, str, str, Status | None]]:
    """(robot, service, instance, status or None) for every live service."""
    alive = bus.alive(keys.all_alive(robot), timeout=timeout)
    statuses = {(s.robot, s.service, s.instance): s for _, s in bus.get(keys.all_status(robot), Status, timeout)}
    rows = []
    for key in alive:
        r, svc, inst = keys.parse_alive(key)
        rows.append((r, svc, inst, statuses.get((r, svc, inst))))
    return rows


def status_lines(st: Status) -> str:
    """A service's counters (``name=value``; byte counts left out) then its latencies
    (``name p50/p99 ms``), a line each: for a table column with ``overflow="fold"``."""
    lines = [f"{k}={v}" for k, v in sorted(st.counters.items()) if not k.endswith(".bytes")]
    lines += [f"{k} {v['p50']:.1f}/{v['p99']:.1f} ms" for k, v in sorted(st.latency_ms.items())]
    return "\n".join(lines)


def run_status(args) -> int:
    # a bad CABBAGE_* value is a SettingsError naming the variable; a CABBAGE_CONFIG file may be a
    # service's, of which only the bus endpoints are read
    settings = load(BusSettings, file_may_hold_others=True)
    if "CABBAGE_ZENOH_OPEN_TIMEOUT_S" not in os.environ:
        # a service waits a minute for its router to come up; a question asked by hand should not
        settings = settings.model_copy(update={"zenoh_open_timeout_s": max(args.timeout, 5.0)})
    t0 = time.monotonic()
    try:
        bus = ZenohBus.open(settings)
    except NoRouterError:
        # a client whose router does not answer: the same news as a peer that links to nothing
        if args.json:
            print("[]")
            return 1
        where = ("the endpoints of CABBAGE_ZENOH_CONFIG" if settings.zenoh_config else "CABBAGE_ZENOH_CONNECT")
        print(f"no live service found (robot {args.robot!r}): nothing answers at "
              f"{', '.join(connect_endpoints(settings)) or settings.zenoh_config} ({where}; a client gave up after "
              f"{time.monotonic() - t0:.1f} s); is the robot's router up, and are they its (tcp/127.0.0.1:7447 on "
              "the robot)?")
        return 1
    with bus:
        rows = collect(bus, args.robot, args.timeout)
        linked = bus.links() > 0
    endpoints = ", ".join(bus.connect_endpoints) or "none"
    if args.json:
        print(json.dumps([{"robot": r, "service": s, "instance": i,
                           "status": st.model_dump() if st else None} for r, s, i, st in rows], indent=2))
        return 0 if rows else 1
    if not rows:
        if not bus.connect_endpoints and not linked:
            print(f"no live service found (robot {args.robot!r}): no endpoint to ask; set CABBAGE_ZENOH_CONNECT to "
                  "the robot's router (tcp/127.0.0.1:7447 on the robot) or a peer, or CABBAGE_ZENOH_CONFIG to a "
                  "Zenoh config file")
        elif linked:
            print(f"no live service found (robot {args.robot!r}): the router or peer at {endpoints} answered, "
                  "but no service of that robot is up behind it")
        else:
            print(f"no live service found (robot {args.robot!r}): nothing answers at {endpoints} "
                  f"({bus.connect_source or 'CABBAGE_ZENOH_CONNECT'}); point CABBAGE_ZENOH_CONNECT at the "
                  "robot's router (tcp/127.0.0.1:7447 on the robot) or a peer")
        return 1
    from rich.console import Console
    from rich.table import Table

    table = Table(title="cabbage services")
    # One column of counters and latencies, a line each, folded rather than cut where the terminal
    # is narrow (an ssh session, a pipe: 80 columns), so every name and value stays whole.
    for col in ("robot/service/instance", "pid", "up (s)"):
        table.add_column(col, overflow="fold")
    table.add_column("counters; latency p50/p99 ms", overflow="fold")
    for r, s, i, st in rows:
        if st is None:
            table.add_row(f"{r}/{s}/{i}", "?", "?", "(alive, no status answer)")
            continue
        table.add_row(f"{r}/{s}/{i}", str(st.pid), f"{st.uptime_s:.0f}", status_lines(st))
    con = Console()
    con.print(table)
    # what each service refused last, and why (the counters above say how often); a service that
    # copies its payloads rather than share memory, and why
    for r, s, i, st in rows:
        for counter, reason in sorted(((st.info or {}).get("last_errors") or {}).items()) if st else ():
            con.print(f"{r}/{s}/{i} {counter}: {reason}", markup=False, highlight=False)
        shared = (st.info or {}).get("shared_memory", "on") if st else "on"
        if shared != "on":
            con.print(f"{r}/{s}/{i} shared memory {shared}", markup=False, highlight=False)
    return 0
