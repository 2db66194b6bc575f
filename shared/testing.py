"""Helpers for tests that use real Zenoh sessions and real processes on 127.0.0.1."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

from shared.settings import ServiceSettings

REPO = Path(__file__).resolve().parent.parent


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port that is free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peer_env(listen_port: int | None = None, connect_ports: tuple[int, ...] = (), **extra: str) -> dict[str, str]:
    """Environment for a service process: peer mode on loopback, scouting off, explicit endpoints."""
    env = dict(os.environ)
    env["CABBAGE_ZENOH_MODE"] = "peer"
    env["CABBAGE_ZENOH_MULTICAST"] = "false"
    env["CABBAGE_ZENOH_LISTEN"] = f"tcp/127.0.0.1:{listen_port}" if listen_port else "tcp/127.0.0.1:0"
    env["CABBAGE_ZENOH_CONNECT"] = ",".join(f"tcp/127.0.0.1:{p}" for p in connect_ports)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


def peer_settings(listen_port: int | None = None, connect_ports: tuple[int, ...] = (),
                  cls: type[ServiceSettings] = ServiceSettings, **kw) -> ServiceSettings:
    """Settings for an in-process session: peer mode on loopback, scouting off."""
    return cls(zenoh_mode="peer", zenoh_multicast=False,
               zenoh_listen=[f"tcp/127.0.0.1:{listen_port}"] if listen_port else ["tcp/127.0.0.1:0"],
               zenoh_connect=[f"tcp/127.0.0.1:{p}" for p in connect_ports], **kw)


def client_settings(router_port: int, cls: type[ServiceSettings] = ServiceSettings, **kw) -> ServiceSettings:
    """Settings for a client of a router on loopback.

    Behind a router, sessions must be clients: with gossip scouting off, a router does not relay
    between two *peers* attached to it (measured with eclipse-zenoh 1.10.2).
    """
    return cls(zenoh_mode="client", zenoh_multicast=False, zenoh_listen=[],
               zenoh_connect=[f"tcp/127.0.0.1:{router_port}"], **kw)


def terminate(proc: subprocess.Popen, timeout: float = 5.0) -> tuple[int, float]:
    """SIGTERM a service process and wait for it: (exit code, seconds it took to exit)."""
    import signal
    import time

    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=timeout)
    return rc, time.monotonic() - t0


def spawn(args: list[str], env: dict[str, str], log_path: Path | None = None) -> subprocess.Popen:
    """Start ``python <args>`` in the repo with ``env``; output to ``log_path`` or a pipe."""
    cmd = [sys.executable, *args]
    if log_path is None:
        return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    with open(log_path, "wb") as out:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
