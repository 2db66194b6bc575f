"""The simulated stack as real processes, started once for the e2e tests of this folder."""

from __future__ import annotations

import argparse
import gc
import os
import time
from pathlib import Path

import pytest

from services.stack.demo import _router_port
from services.stack.launcher import REPO, Launcher
from services.stack.observe import Observer
from services.stack.run import local_graph
from shared.bus import ZenohBus
from shared.service import freeze_startup_heap
from shared.testing import client_settings

WEIGHTS = REPO / "services" / "detector" / "weights"


class Stack:
    """A running sim stack: its launcher, an observing client, and where its logs go."""

    def __init__(self, tmp: Path, scale: tuple[str, ...] = ()):
        args = argparse.Namespace(compose=REPO / "docker-compose.yml", only=None, free_ports=True, scale=list(scale))
        os.environ.setdefault("CABBAGE_ROUTER_LISTEN", "tcp/0.0.0.0:7447")
        self.nodes, self.port_map = local_graph(args, ["sim"])
        self.port = _router_port(self.nodes)
        self.log = open(tmp / "stack.log", "w")  # noqa: SIM115 (closed by close())
        self.launcher = Launcher(self.nodes, out=self.log, restart=True, log_dir=tmp / "logs")
        self.launcher.start()
        self.bus = ZenohBus.open(client_settings(self.port, zenoh_open_timeout_s=60))
        self.robot = next(n.env["CABBAGE_ROBOT"] for n in self.nodes if "CABBAGE_ROBOT" in n.env)
        # the scene the simulator plays, so the observer can also score fusion alone (against
        # the ray through each detected box centre), as `cabbage demo` does
        sim_url = next((n.env["CABBAGE_SIM_URL"] for n in self.nodes if n.env.get("CABBAGE_SIM_URL")), None)
        self.observer = Observer(self.bus, self.robot, sim_url=sim_url)
        # this process stamps each arrival: a full collection over everything pytest holds would
        # read as the stack's latency (the services freeze theirs the same way)
        freeze_startup_heap()
        self.tmp = tmp

    def logs(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text()[-6000:]

    def wait_objects(self, timeout: float, after: float | None = None) -> float | None:
        """Seconds until an Objects message arrives (after monotonic time ``after``), or None."""
        t0 = time.monotonic()
        start = after if after is not None else t0
        while time.monotonic() - t0 < timeout:
            with self.observer._lock:
                if self.observer.frame_times and self.observer.frame_times[-1] > start:
                    return self.observer.frame_times[-1] - start
            time.sleep(0.05)
        return None

    def close(self) -> None:
        self.bus.close()
        self.launcher.stop()
        self.log.close()
        gc.unfreeze()


def running_stack(tmp: Path, scale: tuple[str, ...] = ()):
    """A `Stack` that has delivered objects (the test fails within 90 s otherwise), closed after."""
    if not (WEIGHTS / "scew-yolov8.onnx").exists():
        pytest.fail(f"the shipped detector weights are missing from {WEIGHTS}")
    s = Stack(tmp, scale)
    try:
        if s.wait_objects(90) is None:
            pytest.fail("the stack delivered no objects within 90 s:\n" + s.logs())
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """Module-scoped: the stack (its UDP ports and CPU) is gone before the next test module runs."""
    yield from running_stack(tmp_path_factory.mktemp("stack"))
