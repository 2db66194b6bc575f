"""Whether this process can take part in Zenoh's shared memory without losing messages.

Zenoh (eclipse-zenoh 1.10) locks in RAM every shared-memory segment a session makes (its own pool,
16 MiB by default) or maps (each publisher's pool that sends to it). A process may lock memory
past its RLIMIT_MEMLOCK only with CAP_IPC_LOCK; Linux's usual limit is 8 MiB. Without either, the
session still negotiates shared memory with its neighbours: a segment it cannot map fails with
ENOMEM and each message carried in it is lost (1 of 30 images arrived, 2026-12-24,
tests/shared/test_shm_lock.py). The bus asks :func:`lock_capacity` before it opens a session and
turns shared memory off where the answer is no; the payloads are then copied to and from it.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import NamedTuple

from shared.endpoints import config_get

CAP_IPC_LOCK = 14  # linux/capability.h
DEFAULT_POOL_BYTES = 16 * 1024 * 1024  # transport/shared_memory/transport_optimization/pool_size
# A session's own pool and the pools of 15 publishers it receives from (the stack has 6 or 7).
SEGMENTS = 16
LOCK_NEEDED_BYTES = SEGMENTS * DEFAULT_POOL_BYTES
try:
    import resource

    RLIM_INFINITY = resource.RLIM_INFINITY
except ImportError:  # pragma: no cover - not on Linux
    resource = None
    RLIM_INFINITY = -1

log = logging.getLogger("cabbage.bus")
_warned = False
# What the latest session of this process got, for its status: "on", or "off" and why; None before one.
state: str | None = None


class LockCapacity(NamedTuple):
    ok: bool
    reason: str  # why not, where it cannot; empty where it can


def _mib(n: int) -> str:
    return f"{n / (1024 * 1024):g} MiB"


def has_ipc_lock(status_text: str) -> bool:
    """Whether /proc/<pid>/status text shows CAP_IPC_LOCK in the effective set."""
    for line in status_text.splitlines():
        if line.startswith("CapEff:"):
            return bool(int(line.split()[1], 16) >> CAP_IPC_LOCK & 1)
    return False


def initial_user_namespace(uid_map: str) -> bool:
    """Whether /proc/<pid>/uid_map text is the initial user namespace's (every uid maps to itself).

    mlock asks for CAP_IPC_LOCK in the initial namespace: in another (rootless Docker or Podman,
    an unprivileged LXC) CapEff shows the bit, but the lock limit still holds."""
    return uid_map.split() == ["0", "0", "4294967295"]


def _read(*paths: str) -> str | None:
    for path in paths:
        try:
            return Path(path).read_text()
        except OSError:
            continue
    return None


def lock_capacity(status_text: str | None = None, limit: int | None = None,
                  pool_bytes: int = DEFAULT_POOL_BYTES, uid_map: str = "0 0 4294967295") -> LockCapacity:
    """Can this process lock the segments of a session with pools of ``pool_bytes``?

    ``status_text`` (/proc/thread-self/status: capabilities are per thread), ``limit`` (the soft
    RLIMIT_MEMLOCK) and, with them read here, ``uid_map`` are the process's where not given. Off
    Linux the answer is yes: none of them is there to ask.
    """
    if status_text is None or limit is None:
        if not sys.platform.startswith("linux") or resource is None:
            return LockCapacity(True, "")
        if status_text is None:
            status_text = _read("/proc/thread-self/status", "/proc/self/status")
            if status_text is None:
                return LockCapacity(True, "")
            uid_map = _read("/proc/self/uid_map") or uid_map
        if limit is None:
            limit = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    cap = has_ipc_lock(status_text) and initial_user_namespace(uid_map)
    if cap or limit == RLIM_INFINITY or limit >= SEGMENTS * pool_bytes:
        return LockCapacity(True, "")
    without = ("CAP_IPC_LOCK (it holds it only in a user namespace of its own, which mlock does not count)"
               if has_ipc_lock(status_text) else "CAP_IPC_LOCK")
    return LockCapacity(False, f"this process may lock {_mib(limit)} (RLIMIT_MEMLOCK) without {without}, and Zenoh "
                               f"locks each {_mib(pool_bytes)} shared-memory segment it makes or maps, losing every "
                               f"message in one it cannot lock (up to {SEGMENTS} segments: {_mib(SEGMENTS * pool_bytes)})")


HOW_TO_ENABLE = ("To use it, give the process CAP_IPC_LOCK (compose: cap_add: [IPC_LOCK]) or a higher lock limit: "
                 "an ordinary user's hard limit is raised in /etc/security/limits.d (`USER - memlock unlimited`, "
                 "then log in again), a systemd unit's by LimitMEMLOCK=infinity, a container's by ulimits: memlock: -1")


def guard(conf, where: str) -> None:
    """Turn shared memory off in the ``zenoh.Config`` ``conf`` where this process cannot lock its
    segments (warned once per process); :data:`state` says what the session gets, naming ``where``
    the config came from (a setting or a file) where that turns it off."""
    global _warned, state
    if not config_get(conf, "transport/shared_memory/enabled", True):  # a file without the key: Zenoh's default
        state = f"off ({where} turns it off)"
        return
    pool = config_get(conf, "transport/shared_memory/transport_optimization/pool_size")
    cap = lock_capacity(pool_bytes=pool if isinstance(pool, int) and pool > 0 else DEFAULT_POOL_BYTES)
    if cap.ok:
        state = "on"
        return
    conf.insert_json5("transport/shared_memory/enabled", "false")
    state = f"off: {cap.reason}"
    if not _warned:
        _warned = True
        log.warning("shared memory off for this process: %s; payloads are copied to and from it instead. %s",
                    cap.reason, HOW_TO_ENABLE)
