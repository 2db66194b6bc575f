"""``cabbage up``: run the compose graph as local processes, logs prefixed per service.

Each node is started with its compose environment over ours (``CABBAGE_*`` settings, endpoints
rewritten to 127.0.0.1). Ctrl-C or SIGTERM stops them in reverse start order: SIGTERM first, SIGKILL
after a grace period. A node that exits on its own is reported and, with ``restart=True``, started
again after a back-off, as compose's ``restart: unless-stopped`` would, except that one failing over
and over (``max_restarts`` non-zero exits in a row, each within ``stable_s`` of its start) is given
up on rather than restarted for ever. :meth:`Launcher.failures` says which nodes ended in failure:
given up on, exited non-zero and not restarted, or exited non-zero (or had to be killed) at stop.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Self

from services.stack.graph import Node
from shared import shm

log = logging.getLogger("cabbage.up")

_COLOURS = ["36", "33", "35", "32", "34", "31", "96", "93", "95", "92"]
REPO = Path(__file__).resolve().parents[2]


# Each service runs under this exec wrapper (Linux): it asks the kernel to send it SIGTERM, a clean
# stop, when the launcher's spawning thread dies, then becomes the service (same pid). So a
# `cabbage up` killed -9, or by the OOM killer, does not leave its services holding the ports and
# the sensor: they run in their own sessions and nothing else would tell them. If the launcher
# died before the request was made, the parent is already another process: it exits at once.
# Spawning happens on the thread that calls start() and on the watcher, both alive until stop().
# (A preexec_fn would do the same without the extra interpreter start, about 20 ms, but is not
# safe with the log threads running.)
_EXEC_WITH_PDEATHSIG = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL(None).prctl(1, signal.SIGTERM)\n"  # 1: PR_SET_PDEATHSIG
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(143)\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


def _signal_group(popen: subprocess.Popen, sig: int) -> None:
    """``sig`` to the process group of a node (its own session: the node and what it started)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(popen.pid, sig)


def _wrapped(command: list[str]) -> list[str]:
    if not sys.platform.startswith("linux"):
        return list(command)
    return [sys.executable, "-S", "-c", _EXEC_WITH_PDEATHSIG, str(os.getpid()), *command]


@dataclass
class Proc:
    node: Node
    popen: subprocess.Popen | None = None
    starts: int = 0
    exits: list[int] = field(default_factory=list)
    handled: int = 0  # start count whose exit has been reported
    started_at: float = 0.0  # monotonic time of the latest start
    failed_runs: int = 0  # non-zero exits in a row, each soon after its start
    failure: str | None = None  # why this node ended in failure (see Launcher.failures)
    restart_at: float | None = None  # monotonic time of a restart that is due
    backoff_s: float = 0.1  # the delay before the next restart is twice this (0.2 s, 0.4 s, ... 10 s)


class Launcher:
    """Start, watch and stop the processes of a graph."""

    def __init__(self, nodes: list[Node], out: IO[str] | None = None, restart: bool = True,
                 log_dir: Path | None = None, base_env: dict[str, str] | None = None,
                 max_restarts: int | None = 5, stable_s: float = 30.0):
        self.nodes = nodes
        self.out = out or sys.stdout
        self.restart = restart
        self.max_restarts = max_restarts  # None: restart for ever, as compose does
        self.stable_s = stable_s
        self.log_dir = log_dir
        self.base_env = dict(os.environ if base_env is None else base_env)
        self.procs: dict[str, Proc] = {n.name: Proc(n) for n in nodes}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._width = max((len(n.name) for n in nodes), default=4)
        self._colour = {n.name: _COLOURS[i % len(_COLOURS)] for i, n in enumerate(nodes)}
        self._tty = hasattr(self.out, "isatty") and self.out.isatty()
        self._watcher: threading.Thread | None = None
        self._readers: list[threading.Thread] = []
        self._spawn = threading.Lock()  # a restart and stop() never interleave
        self._state = threading.Lock()  # finished() never sees an exit handled but its restart not yet due
        self._out_broken = False  # the terminal went away (a closed pipe): output goes to the logs only
        self._said: set[str] = set()  # problems already logged once
        self._shm = shm.LockCapacity(True, "")  # whether this user's processes can lock (start asks)

    def _once(self, what: str, msg: str, *args, exception: bool = False) -> None:
        """Log a problem of the launcher's own the first time it happens (with its traceback if
        ``exception``)."""
        if what not in self._said:
            self._said.add(what)
            (log.exception if exception else log.warning)(msg, *args)

    def _emit(self, name: str, line: str) -> None:
        """One prefixed line to the terminal. Never raises: a service's output must keep being read
        (or it blocks on a full pipe) whatever becomes of the terminal."""
        if self._out_broken:
            return
        prefix = f"{name:<{self._width}} | "
        if self._tty:
            prefix = f"\x1b[{self._colour[name]}m{prefix}\x1b[0m"
        text = prefix + line.rstrip("\n") + "\n"
        with self._lock:
            try:
                try:
                    self.out.write(text)
                except UnicodeEncodeError:  # a terminal that is not UTF-8 (LANG=C)
                    enc = getattr(self.out, "encoding", None) or "ascii"
                    self.out.write(text.encode(enc, "backslashreplace").decode(enc))
                self.out.flush()
            except (OSError, ValueError) as exc:  # a closed pipe (`cabbage up | head`), a closed file
                self._out_broken = True
                self._once("out", "the terminal output failed (%s): the services' lines go to --logs only from now",
                           exc)

    def _pump(self, name: str, stream: IO[bytes], log_path: Path | None) -> None:
        """Read one run of a service's output to its end, whatever fails on the way (the log file,
        the terminal): a reader that stopped would leave the service blocked on a full pipe."""
        # the log file lives as long as this run of the service's output, closed explicitly rather
        # than by the collector
        with contextlib.ExitStack() as files:
            sink = None
            if log_path is not None:
                try:
                    sink = files.enter_context(open(log_path, "ab"))
                except OSError as exc:
                    self._once(f"log-{name}", "cannot write %s (%s): %s's output goes to the terminal only", log_path,
                               exc.strerror or exc, name)
            for raw in iter(stream.readline, b""):
                if sink is not None:
                    try:
                        sink.write(raw)
                        sink.flush()
                    except OSError as exc:  # a full disk
                        self._once(f"log-{name}", "writing %s failed (%s): %s's output goes to the terminal only",
                                   log_path, exc.strerror or exc, name)
                        sink = None
                self._emit(name, raw.decode(errors="replace"))
            stream.close()

    def start_node(self, name: str) -> bool:
        """Start ``name``; False (nothing started) once stop() has begun."""
        p = self.procs[name]
        env = dict(self.base_env)
        env.update(p.node.env)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        env.setdefault("PYTHONUNBUFFERED", "1")
        if not self._shm.ok:  # said at start for all of them (the router, from its Zenoh file, says it again)
            env["CABBAGE_ZENOH_SHM"] = "false"
        with self._spawn:
            if self._stop.is_set():
                return False
            p.popen = subprocess.Popen(_wrapped(p.node.command), cwd=REPO, env=env, stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, start_new_session=True)
            p.starts += 1
            p.started_at = time.monotonic()
            p.restart_at = None
        log_path = self.log_dir / f"{name}.log" if self.log_dir else None
        reader = threading.Thread(target=self._pump, args=(name, p.popen.stdout, log_path), daemon=True,
                                  name=f"log-{name}")
        reader.start()
        self._readers = [t for t in self._readers if t.is_alive()] + [reader]
        log.info("started %s (pid %d): %s", name, p.popen.pid, " ".join(p.node.command))
        return True

    def start(self) -> None:
        # The services inherit this process's lock limit and capabilities: where they are too small
        # for Zenoh's segments, each would turn shared memory off and say why (shared/shm.py).
        self._shm = shm.lock_capacity()
        if not self._shm.ok:
            log.warning("shared memory off for every service: %s. %s", self._shm.reason, shm.HOW_TO_ENABLE)
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        for n in self.nodes:
            self.start_node(n.name)
        self._watcher = threading.Thread(target=self._watch, daemon=True, name="watch")
        self._watcher.start()

    def _watch(self) -> None:
        # One pass every 0.2 s over every node: exits are seen within a pass of happening and
        # restarts start when due, so one node's back-off never delays another's restart.
        while not self._stop.wait(0.2):
            for name, p in self.procs.items():
                try:
                    with self._state:
                        self._watch_one(name, p)
                except Exception:  # noqa: BLE001 - the watcher must outlive anything one node does to it
                    self._once(f"watch-{name}", "watching %s failed (said once; the watch goes on)", name,
                               exception=True)

    def _watch_one(self, name: str, p: Proc) -> None:
        if p.restart_at is not None:
            if time.monotonic() >= p.restart_at:
                self.start_node(name)
            return
        if p.popen is None or p.popen.poll() is None or p.handled == p.starts:
            return
        p.handled = p.starts
        rc = p.popen.returncode
        p.exits.append(rc)
        self._emit(name, f"exited with code {rc}")
        _signal_group(p.popen, signal.SIGTERM)  # what it started does not outlive it (nor pile up over restarts)
        if self._stop.is_set():
            return  # stop() judges the exit codes
        if time.monotonic() - p.started_at >= self.stable_s:
            p.failed_runs = 0  # it ran a good while: a fresh fault, not a crash loop
            p.backoff_s = 0.1
        p.failed_runs = p.failed_runs + 1 if rc != 0 else 0
        policy = p.node.restart
        if policy.startswith("on-failure") and rc == 0:
            return  # its work is done: on-failure restarts only a failure
        if not self.restart or policy == "no":
            if rc != 0:
                why = "not restarted" if not self.restart else f"not restarted: restart {policy}"
                p.failure = f"exited with code {rc} ({why})"
            return
        limit, why = self.max_restarts, ""
        if policy.startswith("on-failure:") and (limit is None or int(policy.split(":")[1]) < limit):
            limit, why = int(policy.split(":")[1]), f"restart {policy}; "
        if limit is not None and p.failed_runs > limit:
            p.failure = f"gave up after {limit} restarts ({why}last exit code {rc})"
            self._emit(name, p.failure)
            log.error("%s: %s", name, p.failure)
            return
        p.backoff_s = min(p.backoff_s * 2, 10.0)  # 0.2 s, 0.4 s, ... as compose restarts at once
        self._emit(name, f"restarting in {p.backoff_s:.1f} s")
        p.restart_at = time.monotonic() + p.backoff_s

    def finished(self) -> bool:
        """True once nothing runs and nothing is due to restart (every node ended, or was given up
        on): waiting longer would wait for nothing."""
        if self._watcher is None:
            return False
        with self._state:
            return all(p.restart_at is None and (p.popen is None or (p.popen.poll() is not None and p.handled == p.starts))
                       for p in self.procs.values())

    def alive(self) -> dict[str, bool]:
        return {n: p.popen is not None and p.popen.poll() is None for n, p in self.procs.items()}

    def pid(self, name: str) -> int:
        p = self.procs[name].popen
        if p is None:
            raise KeyError(f"{name} is not running")
        return p.pid

    def stop(self, grace: float = 5.0) -> dict[str, int | None]:
        """Stop every process, as compose does: a service once those that depend on it have
        exited (within ``grace`` in all; then the rest), each with its own process group (what
        it started goes with it); returns their exit codes."""
        with self._spawn:  # a restart under way finishes first, and none starts after
            self._stop.set()
        order = [self.procs[n.name] for n in reversed(self.nodes)]
        running = {p.node.name for p in order if p.popen is not None and p.popen.poll() is None}
        dependents = {n.name: [m.name for m in self.nodes if n.name in m.depends_on] for n in self.nodes}
        deadline = time.monotonic() + grace
        waiting = [p for p in order if p.node.name in running]
        while waiting:
            up = {n for n in running if self.procs[n].popen.poll() is None}
            late = time.monotonic() >= deadline
            for p in list(waiting):
                if late or not any(d in up for d in dependents[p.node.name]):
                    _signal_group(p.popen, signal.SIGTERM)
                    waiting.remove(p)
            if waiting:
                time.sleep(0.05)
        deadline = max(deadline, time.monotonic() + 1.0)  # the last signalled get a second at least
        codes: dict[str, int | None] = {}
        for p in order:
            if p.popen is None:
                continue
            name = p.node.name
            try:
                codes[name] = p.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._emit(name, f"did not stop within {grace:g} s: killed (a service of ours writes the "
                                 "stack of each of its threads to its log first)")
                p.popen.send_signal(signal.SIGUSR1)  # shared.service: dump the stacks, go on
                try:
                    p.popen.wait(0.5)
                except subprocess.TimeoutExpired:
                    pass
                _signal_group(p.popen, signal.SIGKILL)
                codes[name] = p.popen.wait()
                p.failure = p.failure or f"did not stop within {grace:g} s: killed"
            rc = codes[name]
            # a process without a SIGTERM handler ends with -SIGTERM: that is a clean stop too
            if p.failure is None and rc not in (0, -signal.SIGTERM):
                p.failure = (f"exited with code {rc} at stop" if name in running
                             else f"exited with code {rc} and was down at stop")
        for p in order:  # what a service started and left behind (its leader gone): not orphaned
            if p.popen is not None:
                _signal_group(p.popen, signal.SIGKILL)
        if self._watcher is not None:
            self._watcher.join(1.0)
        # the last lines of each service (a stack dump of one that was killed) reach the terminal
        # and the log before this returns; a grandchild still holding a pipe is not waited for
        deadline = time.monotonic() + 2.0
        for t in self._readers:
            t.join(max(0.0, deadline - time.monotonic()))
        return codes

    def failures(self) -> dict[str, str]:
        """The nodes that ended in failure, each with why (empty when all ended well)."""
        return {name: p.failure for name, p in self.procs.items() if p.failure}

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
