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

``up --scale detector=2``: two detector replicas share the frames, each frame detected once; ``up
--scale detector=1``: Compose stops one (SIGTERM), it announces its leave, the other detects every
frame from then on, and no frame goes undetected that a detector did not count.

And the ``robot`` profile's LiDAR path: ``router`` and ``lidar`` (host network) as containers, a
virtual Mid-40 on the host speaking the Livox protocol over real UDP; the lidar service finds it by
its discovery broadcast, as on a robot, and its clouds reach the host through the router.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from typing import Self

import pytest

from services.fusion.service import FusionSettings
from shared import keys
from shared.bus import ZenohBus
from shared.schemas import Detections, PointCloud, Status
from shared.service import wait_for
from shared.settings import ServiceSettings
from shared.testing import REPO, client_settings
from tests.deploy.dockerkit import (
    ObjectsWatch,
    compose_clis,
    farm_files_objects,
    kill_detector_and_time_resume,
)
from tests.router.helpers import make_certs

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

HEALTHCHECKED = 7  # of the sim profile's 8 services: all but mid40-sim, a simulated sensor
FUSION_LAG_S = FusionSettings.model_fields["max_frames"].default / 10 + 0.4  # fusion's hold at 10 Hz, and a margin


def _busy(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:  # as a server binds: a closed connection in TIME_WAIT is no user
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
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
    for port, kind in ((7447, socket.SOCK_STREAM), (7448, socket.SOCK_STREAM), (65000, socket.SOCK_DGRAM),
                       (55000, socket.SOCK_DGRAM)):
        if _busy(port, kind):
            pytest.skip(f"port {port} is in use on this host (a stack running?): the compose file uses it")
    return clis[0]


class Project:
    """The compose file in a project of its own: a copy with .env and deploy/env, fresh certificates."""

    def __init__(self, cli: list[str], engine, image: str, root):
        self.cli, self.engine, self.root = cli, engine, root
        self.name = f"cabbage-test-{uuid.uuid4().hex[:8]}"
        shutil.copy(REPO / "docker-compose.yml", root)
        shutil.copy(REPO / ".env", root)
        shutil.copytree(REPO / "deploy" / "env", root / "deploy" / "env")
        self.certs = make_certs(root / "deploy" / "certs")
        # As on a robot, where the robot's user (uid 1000) made them: the router's key is that user's
        # alone (mode 600), which the router, root with no other capability, reads by DAC_OVERRIDE.
        # (Run by another user than root, the key is that user's already.)
        if os.geteuid() == 0:
            os.chown(self.certs / "router.key", 1000, 1000)
        os.chmod(self.certs / "router.key", 0o600)
        (root / "runs").mkdir()
        self.env = {k: v for k, v in os.environ.items() if not k.startswith(("COMPOSE_", "CABBAGE_"))}
        self.env.update(CABBAGE_IMAGE=image, COMPOSE_PROJECT_NAME=self.name)

    def __call__(self, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run([*self.cli, *args], cwd=self.root, env=self.env, check=False, capture_output=True,
                              text=True, timeout=timeout)

    def all_containers(self) -> list:
        return self.engine.containers.list(all=True, filters={"label": f"com.docker.compose.project={self.name}"})

    def containers(self) -> dict:
        """By service: one container each (a scaled service's replicas: see `replicas`)."""
        return {c.labels["com.docker.compose.service"]: c for c in self.all_containers()}

    def replicas(self, service: str) -> list:
        return [c for c in self.all_containers() if c.labels["com.docker.compose.service"] == service]

    def healthy(self, want: int) -> bool:
        """``want`` containers healthy; fails at once if one has exited."""
        cs = self.all_containers()
        states = {c.name: c.attrs["State"].get("Health", {}).get("Status", c.status) for c in cs}
        assert all(c.status in ("running", "restarting", "created") for c in cs), states
        return sum(s == "healthy" for s in states.values()) == want

    def down(self, *profiles: str) -> None:
        t0 = time.monotonic()
        r = self(*[a for p in profiles for a in ("--profile", p)], "down", "--timeout", "10", timeout=120)
        print(f"down in {time.monotonic() - t0:.1f} s")
        assert r.returncode == 0, r.stderr
        assert not self.all_containers(), f"left after down: {sorted(c.name for c in self.all_containers())}"


def _caps(container) -> tuple[str, str]:
    """The effective capabilities and NoNewPrivs of a process in ``container`` (an exec gets the
    container's own): IPC_LOCK is bit 14 (0x4000), DAC_OVERRIDE bit 1 (0x2)."""
    rc, out = container.exec_run(["grep", "-E", "^(CapEff|NoNewPrivs):", "/proc/self/status"])
    assert rc == 0, out
    fields = dict(line.split(":\t") for line in out.decode().splitlines())
    return fields["CapEff"], fields["NoNewPrivs"]


def test_compose_runs_the_sim_profile_through_a_detector_kill_and_a_router_restart(compose_cli, engine, image,
                                                                                    tmp_path):
    project = Project(compose_cli, engine, image, tmp_path)

    def compose(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return project("--profile", "sim", *args, timeout=timeout)

    try:
        up = compose("up", "-d", "--no-build")
        assert up.returncode == 0, up.stderr
        t0 = time.monotonic()
        assert wait_for(lambda: project.healthy(HEALTHCHECKED), 300, 1), compose("ps").stdout
        print(f"{' '.join(compose_cli)}: {HEALTHCHECKED} services healthy {time.monotonic() - t0:.0f} s after up -d")
        caps = {n: _caps(c) for n, c in project.containers().items()}
        print("capabilities in the containers:", caps)
        assert caps == {n: ("0000000000004002" if n == "router" else "0000000000004000", "1") for n in caps}, caps

        print(f"the farm over TLS filed {farm_files_objects(7448, project.certs, tmp_path)} objects of robot1")

        with ObjectsWatch(7447) as watch:
            resumed = kill_detector_and_time_resume(project.containers()["detector"], watch)
            print(f"detector killed: Compose's restart policy started it again, objects resumed {resumed:.1f} s later")
            restarts = {n: c.attrs["RestartCount"] for n, c in project.containers().items()}
            assert restarts == {**{n: 0 for n in restarts}, "detector": 1}, restarts
            assert resumed <= 5.0, f"objects resumed {resumed:.1f} s after the detector was killed"

            t_restart = time.monotonic()
            r = compose("restart", "router")
            assert r.returncode == 0, r.stderr
            back = watch.resumed_after(t_restart, time.monotonic() + 0.5, timeout=30)
            assert back is not None, {n: c.logs(tail=10).decode(errors="replace")
                                      for n, c in project.containers().items()}
            print(f"router restarted: objects flowed again {back:.1f} s after `restart router` began")
        # Every service is still the one started, reconnected rather than restarted; each answers its check.
        assert wait_for(lambda: project.healthy(HEALTHCHECKED), 60, 1), compose("ps").stdout
        assert {n: c.attrs["RestartCount"] for n, c in project.containers().items()} == restarts
    finally:
        project.down("sim")


class DetectionsWatch:
    """Every Detections message the host sees through the router's published port, as (arrival,
    instance, frame id), and the detectors' status on demand."""

    def __init__(self, robot: str = "robot1", cam: str = "cam0"):
        self.robot, self._lock, self.seen = robot, threading.Lock(), []
        self.bus = ZenohBus.open(client_settings(7447))
        self.bus.subscribe(keys.detections(robot, cam), Detections, self._add, mode="fifo", depth=256)

    def _add(self, d: Detections) -> None:
        with self._lock:
            self.seen.append((time.monotonic(), d.instance, d.header.sync_id))

    def since(self, t0: float, t1: float = float("inf")) -> list[tuple[float, str, int]]:
        with self._lock:
            return [x for x in self.seen if t0 <= x[0] <= t1]

    def status(self, service: str = "detector") -> dict[str, Status]:
        return {s.instance: s for _, s in self.bus.get(keys.service_status(self.robot, service), Status,
                                                        timeout=3.0)}

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.bus.close()


def _frames(got: list[tuple[float, str, int]]) -> tuple[Counter, Counter]:
    """Detections per instance and per frame id."""
    return Counter(i for _, i, _ in got), Counter(f for _, _, f in got)


def test_compose_scales_the_detector_out_to_two_and_back_to_one(compose_cli, engine, image, tmp_path):
    """`up --scale detector=2`: two replicas (CABBAGE_INSTANCE=auto names each by its container)
    share the frames, each frame detected once; `up --scale detector=1`: Compose stops one replica
    (SIGTERM), which leaves gracefully, and the other takes every frame from then on."""
    project = Project(compose_cli, engine, image, tmp_path)

    def compose(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return project("--profile", "sim", *args, timeout=timeout)

    try:
        up = compose("up", "-d", "--no-build", "--scale", "detector=2")
        assert up.returncode == 0, up.stderr
        assert wait_for(lambda: project.healthy(HEALTHCHECKED + 1), 300, 1), compose("ps").stdout
        assert len(project.replicas("detector")) == 2
        with DetectionsWatch() as watch:
            assert wait_for(lambda: len({i for _, i, _ in watch.since(0)}) == 2, 60), watch.since(0)[-5:]
            time.sleep(2)  # past the newcomer's join
            t0 = time.monotonic()
            time.sleep(15)
            t1 = time.monotonic()
            by_instance, per_frame = _frames(watch.since(t0))
            twice = sorted(f for f, n in per_frame.items() if n > 1)
            report = (f"two replicas: {len(per_frame)} frames in {t1 - t0:.1f} s, by {dict(by_instance)}, "
                      f"{len(twice)} detected twice")
            print(report)
            assert len(by_instance) == 2 and min(by_instance.values()) >= 0.25 * len(per_frame), report
            assert len(twice) <= 0.02 * len(per_frame), report
            assert len(per_frame) >= 8 * (t1 - t0), report

            # Back to one: Compose stops a replica with SIGTERM; it announces its leave and the other takes over.
            # fusion counts a frame unused as it leaves its hold, 16 frames (1.6 s) after a detector
            # counts its drop: its counters are read that much after the detectors' at both ends
            before = watch.status()
            time.sleep(FUSION_LAG_S)
            fusion_before = watch.status("fusion")
            t_in = time.monotonic()
            r = compose("up", "-d", "--no-build", "--no-recreate", "--scale", "detector=1", timeout=120)
            assert r.returncode == 0, r.stderr
            t_done = time.monotonic()
            left = project.replicas("detector")
            assert len(left) == 1, [c.name for c in left]
            time.sleep(10)
            t_end = time.monotonic()
            after = watch.status()
            time.sleep(FUSION_LAG_S)
            fusion_after = watch.status("fusion")
            (stayed,) = after
            (gone,) = set(before) - {stayed}
            alone_by, alone = _frames(watch.since(t_done + 1, t_end))
            _, across = _frames(watch.since(t_in, t_end))
            # fusion counts each frame sync gave it that no detections came for
            unused = sum(st.counters.get("join.frames_unused", 0) - fusion_before[i].counters.get("join.frames_unused", 0)
                         for i, st in fusion_after.items())
            grew = {k: v - before[stayed].counters.get(k, 0) for k, v in after[stayed].counters.items()
                    if v != before[stayed].counters.get(k, 0) and not k.endswith(("published", "received"))}
            drops = grew.get("frames.skipped", 0) + grew.get("frames.takeover_dropped", 0)
            report = (f"scale-in took {t_done - t_in:.1f} s; the staying replica's counters grew {grew}; alone after it: {len(alone)} frames in "
                      f"{t_end - t_done - 1:.1f} s by {dict(alone_by)}; across it: {len(across)} frames detected, "
                      f"{sum(n > 1 for n in across.values())} twice, fusion's frames with no detections {unused}, "
                      f"the staying replica's drops {drops}")
            print(report)
            assert after[stayed].info["members"][gone]["leave_ns"] is not None, after[stayed].info["members"]
            assert set(alone_by) == {stayed} and len(alone) >= 8 * (t_end - t_done - 1), report
            # A frame nobody detected is one the staying replica skipped while busy (counted), or one of
            # the leaving replica's last moments, whose counters leave with it.
            assert unused <= drops + 3, report
            restarts = {c.name: c.attrs["RestartCount"] for c in project.all_containers()}
            assert set(restarts.values()) == {0}, restarts
    finally:
        project.down("sim")


def test_the_robot_profiles_lidar_finds_a_mid40_by_its_broadcast_and_publishes_its_clouds(compose_cli, engine,
                                                                                         image, tmp_path):
    project = Project(compose_cli, engine, image, tmp_path)
    sensor = None
    try:
        up = project("--profile", "robot", "up", "-d", "--no-build", "router", "lidar")
        assert up.returncode == 0, up.stderr
        # the sensor on the host: its discovery broadcast to 55000, its command port 65000, real UDP
        sensor = subprocess.Popen([sys.executable, "-m", "shared.cli", "lidar", "virtual", "--duration", "120"],
                                  cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.STDOUT)
        assert wait_for(lambda: project.healthy(2), 120, 1), project("ps").stdout
        clouds = []
        settings = ServiceSettings(zenoh_mode="client", zenoh_connect=["tcp/127.0.0.1:7447"], zenoh_listen=[])
        with ZenohBus.open(settings) as bus:
            bus.subscribe(keys.cloud("robot1", "lidar0"), PointCloud, clouds.append, mode="fifo", depth=256)
            assert wait_for(lambda: clouds, 30), project.containers()["lidar"].logs(tail=20).decode(errors="replace")
            n0, t0 = len(clouds), time.monotonic()
            time.sleep(5)
            got, took = clouds[n0:], time.monotonic() - t0
        points = sum(len(c.xyz) for c in got)
        print(f"robot profile: lidar found the Mid-40 by its broadcast; {len(got) / took:.1f} clouds/s, "
              f"{points / took:,.0f} points/s")
        assert len(got) / took >= 15, len(got)  # CABBAGE_FRAME_PERIOD_MS=50 (deploy/env/lidar.env): 20 a second
        assert points / took >= 80_000, points  # the Mid-40's 100,000 points a second
    finally:
        if sensor is not None:
            sensor.terminate()
            sensor.wait(10)
        project.down("robot")
