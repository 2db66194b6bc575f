"""``docker compose --profile sim up`` itself, where a Compose and a Docker engine answer (slow).

test_docker_sim.py starts the file's services one by one through the docker SDK; this one hands the
file to Compose (the v2 plugin, else v1's ``docker-compose``) unchanged, in a project of its own:
a copy of docker-compose.yml, .env and deploy/env in a temporary folder, with certificates from
deploy/make-certs.sh's recipe in its deploy/certs, so the checkout's own certificates and runs/ are
not touched. The image is the one conftest.py builds, through CABBAGE_IMAGE. The file's fixed host
ports (7447 on the loopback and 7448 for the router, 65000 for the virtual Mid-40) must be free:
skipped, naming the one in use, where a stack already runs on this host.

Checked: every service with a healthcheck turns healthy; the farm on the host files objects over
TLS; the detector's process killed, Compose's restart policy starts it again, objects resume within
5 s and nothing else restarts; ``restart router``: objects flow again through the new router, every
service reconnected (the lidar on the host network among them); ``down`` removes it all.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
import uuid

import pytest

from shared.service import wait_for
from shared.testing import REPO
from tests.deploy.dockerkit import (
    ObjectsWatch,
    compose_clis,
    farm_files_objects,
    kill_detector_and_time_resume,
)
from tests.router.helpers import make_certs

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

HEALTHCHECKED = 7  # of the sim profile's 8 services: all but mid40-sim, a simulated sensor


def _busy(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return True
    return False


@pytest.fixture
def compose_cli():
    clis = compose_clis()
    if not clis:
        pytest.skip("no Compose here (neither `docker compose` nor `docker-compose` answers `version`)")
    for port, kind in ((7447, socket.SOCK_STREAM), (7448, socket.SOCK_STREAM), (65000, socket.SOCK_DGRAM)):
        if _busy(port, kind):
            pytest.skip(f"port {port} is in use on this host (a stack running?): the compose file publishes it")
    return clis[0]


def test_compose_runs_the_sim_profile_through_a_detector_kill_and_a_router_restart(compose_cli, engine, image,
                                                                                    tmp_path):
    project = f"cabbage-test-{uuid.uuid4().hex[:8]}"
    shutil.copy(REPO / "docker-compose.yml", tmp_path)
    shutil.copy(REPO / ".env", tmp_path)
    shutil.copytree(REPO / "deploy" / "env", tmp_path / "deploy" / "env")
    certs = make_certs(tmp_path / "deploy" / "certs")
    (tmp_path / "runs").mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("COMPOSE_", "CABBAGE_"))}
    env.update(CABBAGE_IMAGE=image, COMPOSE_PROJECT_NAME=project)

    def compose(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run([*compose_cli, "--profile", "sim", *args], cwd=tmp_path, env=env, check=False,
                              capture_output=True, text=True, timeout=timeout)

    def containers() -> dict:
        return {c.labels["com.docker.compose.service"]: c
                for c in engine.containers.list(all=True, filters={"label": f"com.docker.compose.project={project}"})}

    try:
        up = compose("up", "-d", "--no-build")
        assert up.returncode == 0, up.stderr
        t0 = time.monotonic()

        def healthy() -> bool:
            states = {n: c.attrs["State"].get("Health", {}).get("Status", c.status) for n, c in containers().items()}
            assert all(c.status in ("running", "restarting", "created") for c in containers().values()), states
            return sum(s == "healthy" for s in states.values()) == HEALTHCHECKED

        assert wait_for(healthy, 300, 1), compose("ps").stdout
        print(f"{' '.join(compose_cli)}: {HEALTHCHECKED} services healthy {time.monotonic() - t0:.0f} s after up -d")

        print(f"the farm over TLS filed {farm_files_objects(7448, certs, tmp_path)} objects of robot1")

        with ObjectsWatch(7447) as watch:
            resumed = kill_detector_and_time_resume(containers()["detector"], watch)
            print(f"detector killed: Compose's restart policy started it again, objects resumed {resumed:.1f} s later")
            restarts = {n: c.attrs["RestartCount"] for n, c in containers().items()}
            assert restarts == {**{n: 0 for n in restarts}, "detector": 1}, restarts
            assert resumed <= 5.0, f"objects resumed {resumed:.1f} s after the detector was killed"

            t_restart = time.monotonic()
            r = compose("restart", "router")
            assert r.returncode == 0, r.stderr
            back = watch.resumed_after(t_restart, time.monotonic() + 0.5, timeout=30)
            assert back is not None, {n: c.logs(tail=10).decode(errors="replace") for n, c in containers().items()}
            print(f"router restarted: objects flowed again {back:.1f} s after `restart router` began")
        # Every service is still the one started, reconnected rather than restarted; each answers its check.
        assert wait_for(healthy, 60, 1), compose("ps").stdout
        assert {n: c.attrs["RestartCount"] for n, c in containers().items()} == {**restarts}
    finally:
        t_down = time.monotonic()
        down = compose("down", "--timeout", "10", timeout=120)
        left = containers()
        print(f"down in {time.monotonic() - t_down:.1f} s")
    assert down.returncode == 0, down.stderr
    assert not left, f"left after down: {sorted(left)}"
