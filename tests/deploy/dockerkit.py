"""Helpers of the image tests (fixtures in conftest.py): the farm on the host, the objects the host
sees, the detector's kill."""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Self

from shared import keys
from shared.bus import ZenohBus
from shared.schemas import Objects
from shared.service import wait_for
from shared.settings import ServiceSettings
from shared.testing import REPO


def compose_clis() -> list[list[str]]:
    """Compose front ends on this machine: the v2 plugin (``docker compose``), v1 (``docker-compose``)."""
    found = []
    for cli in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(cli[0]) and subprocess.run([*cli, "version"], check=False, capture_output=True).returncode == 0:
            found.append(cli)
    return found


# Inside a container: SIGKILL the service, the child of docker-init (compose's `init: true`, PID 1),
# as a crash would end it (an exec'd process is no child of PID 1, so it kills only the service).
KILL_SERVICE = """
import os, signal
pids = open("/proc/1/task/1/children").read().split()
assert pids, "no process under the container's init"
for pid in pids:
    os.kill(int(pid), signal.SIGKILL)
"""


def farm_rows(db: Path) -> int:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
            return con.execute("SELECT COUNT(*) FROM objects WHERE robot = 'robot1'").fetchone()[0]
    except sqlite3.OperationalError:  # not created yet
        return 0


def farm_files_objects(tls_port: int, certs: Path, tmp_path: Path, want: int = 100) -> int:
    """`cabbage farm` on the host through the router's published TLS port with the farm's
    certificate until it has filed ``want`` objects of robot1 (30 s at most), then SIGTERM: the
    count filed. Fails with the farm's log if it files fewer or does not exit cleanly."""
    db, log = tmp_path / "farm.sqlite", tmp_path / "farm.log"
    with open(log, "wb") as out:
        farm = subprocess.Popen(
            [sys.executable, "-m", "shared.cli", "farm", "--connect", f"tls/127.0.0.1:{tls_port}",
             "--ca", str(certs / "ca.pem"), "--cert", str(certs / "farm.pem"), "--key", str(certs / "farm.key"),
             "--db", str(db), "--no-live", "--refresh", "0.5"],
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=out, stderr=subprocess.STDOUT)
    try:
        filed = wait_for(lambda: farm_rows(db) >= want, 30, 0.5)
    finally:
        farm.send_signal(signal.SIGTERM)
        try:
            rc = farm.wait(15)
        except subprocess.TimeoutExpired:
            farm.kill()
            farm.wait()
            rc = "no exit 15 s after SIGTERM"
    assert filed, log.read_text()
    assert rc == 0, log.read_text()
    return farm_rows(db)


class ObjectsWatch:
    """Arrival times (monotonic) of the Objects messages the host sees through ``router_port``."""

    def __init__(self, router_port: int):
        settings = ServiceSettings(zenoh_mode="client", zenoh_connect=[f"tcp/127.0.0.1:{router_port}"],
                                   zenoh_listen=[])
        self.arrivals: list[float] = []
        self._bus = ZenohBus.open(settings)
        self._bus.subscribe(keys.all_objects(), Objects, lambda m: self.arrivals.append(time.monotonic()), mode="fifo")

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self._bus.close()

    def flowing(self, timeout: float = 10) -> bool:
        n = len(self.arrivals)
        return wait_for(lambda: len(self.arrivals) >= n + 5, timeout)

    def resumed_after(self, t_event: float, settled: float, timeout: float = 20) -> float | None:
        """Seconds from ``t_event`` to the first arrival after ``settled`` (what was in flight
        before has landed by then); None if nothing comes within ``timeout``."""
        if not wait_for(lambda: self.arrivals and self.arrivals[-1] > settled, timeout, 0.05):
            return None
        return next(t for t in self.arrivals if t > settled) - t_event


def kill_detector_and_time_resume(detector, watch: ObjectsWatch) -> float:
    """SIGKILL the detector's process from inside its container; the engine restarts it by the
    restart policy. Seconds from the kill until objects arrive again."""
    assert watch.flowing(), "the host sees no objects through the published port"
    t_kill = time.monotonic()
    # detached: the container's end takes the killer with it, so its own exit status is no news
    detector.exec_run(["python", "-c", KILL_SERVICE], detach=True)

    def restarted() -> bool:
        detector.reload()
        return detector.attrs["RestartCount"] >= 1 and detector.status == "running"

    assert wait_for(restarted, 10, 0.05), detector.attrs["State"]
    resumed = watch.resumed_after(t_kill, time.monotonic() + 0.5)
    assert resumed is not None, detector.logs(tail=20).decode(errors="replace")
    return resumed
