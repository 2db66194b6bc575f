"""Where a Docker engine answers: build the image with the docker SDK and run the sim profile.

Skipped, saying why, where the docker SDK is not installed, no engine answers, or the base image or
torch's index is out of reach. The graph (commands, settings, order) is read with the same loader as
`cabbage up` from docker-compose.yml; containers get the compose file's healthchecks, IPC namespace
and networking: mid40-sim and lidar-sim on the host's network, the virtual sensor on its loopback,
lidar-sim reaching the router through the port the router publishes on 127.0.0.1. Two ports differ
from the file's, so the test does not collide with a stack already running on the host: the
router's published ports (free, 7447 and 7448 in the file) and the sensor's command port
(CABBAGE_MID40_PORT, free, 65000 by default). The router gets certificates from deploy/make-certs.sh
mounted where the file mounts deploy/certs, and a farm on the host files the objects it receives
through the TLS port. Last, the detector's process is killed: the engine restarts it by the file's
restart policy, objects resume within 5 s and no other container restarts.
"""

from __future__ import annotations

import io
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tarfile
import time
import urllib.request
import uuid

import pytest

from shared import keys
from shared.bus import ZenohBus
from shared.schemas import Objects
from shared.service import wait_for
from shared.settings import ServiceSettings
from shared.testing import REPO, free_port
from tests.router.helpers import make_certs

docker = pytest.importorskip("docker", reason="the docker SDK is not installed (`pip install docker`)")

COMPOSE = REPO / "docker-compose.yml"
TAG = "cabbage-perception:test"
# Where Docker Hub or PyTorch's wheel index is out of reach (an air-gapped site, a registry mirror):
# build arguments for deploy/Dockerfile as KEY=VALUE words, e.g.
#   CABBAGE_DOCKER_BUILD_ARGS="BASE_IMAGE=mirror.local/python:3.11-slim TORCH_INDEX=http://mirror.local/whl/cpu"
# and the network the build's RUN steps use (CABBAGE_DOCKER_BUILD_NETWORK=host reaches a mirror on the host).
def _build_args(text: str) -> dict[str, str]:
    bad = [w for w in text.split() if "=" not in w.strip("=")]
    if bad:
        raise ValueError(f"CABBAGE_DOCKER_BUILD_ARGS: {', '.join(map(repr, bad))}: not KEY=VALUE")
    return dict(w.split("=", 1) for w in text.split())


BUILD_ARGS = _build_args(os.environ.get("CABBAGE_DOCKER_BUILD_ARGS", ""))
BUILD_NETWORK = os.environ.get("CABBAGE_DOCKER_BUILD_NETWORK") or None

COUNT_OBJECTS = """
import sys, time
from shared import keys
from shared.bus import ZenohBus
from shared.settings import ServiceSettings
from shared.schemas import Objects
got = []
with ZenohBus.open(ServiceSettings(zenoh_mode="client", zenoh_listen=[])) as bus:
    bus.subscribe(keys.all_objects(), Objects, got.append, mode="fifo")
    time.sleep(float(sys.argv[1]))
print(len(got), sum(len(m.objects) for m in got))
"""


# Inside a container: SIGKILL the service, the child of docker-init (compose's `init: true`, PID 1),
# as a crash would end it (an exec'd process is no child of PID 1, so it kills only the service).
KILL_SERVICE = """
import os, signal
pids = open("/proc/1/task/1/children").read().split()
assert pids, "no process under the container's init"
for pid in pids:
    os.kill(int(pid), signal.SIGKILL)
"""


@pytest.fixture(scope="module")
def engine():
    try:
        client = docker.from_env(timeout=10)
        client.ping()
    except docker.errors.DockerException as exc:
        pytest.skip(f"no Docker engine answers ({exc.__class__.__name__}: {exc})")
    yield client
    client.close()


def _dockerfile_default(arg: str) -> str:
    """The default deploy/Dockerfile gives build argument `arg` (`ARG NAME=VALUE`)."""
    for line in (REPO / "deploy" / "Dockerfile").read_text().splitlines():
        if line.startswith(f"ARG {arg}="):
            return line.split("=", 1)[1].strip()
    raise AssertionError(f"deploy/Dockerfile has no ARG {arg}=...")


@pytest.fixture(scope="module")
def build_inputs(engine):
    """The base image and torch's index the build will use: skipped, saying so, where either is out
    of reach (a machine without Docker Hub or PyTorch's index; see CABBAGE_DOCKER_BUILD_ARGS)."""
    base = BUILD_ARGS.get("BASE_IMAGE", _dockerfile_default("BASE_IMAGE"))
    index = BUILD_ARGS.get("TORCH_INDEX", _dockerfile_default("TORCH_INDEX"))
    hint = "set CABBAGE_DOCKER_BUILD_ARGS='BASE_IMAGE=... TORCH_INDEX=...' to mirrors (deploy/README.md)"
    try:
        engine.images.get(base)
    except docker.errors.ImageNotFound:
        try:
            engine.images.pull(base)
        except docker.errors.DockerException as exc:
            pytest.skip(f"base image {base} is neither here nor pullable ({exc.__class__.__name__}: {exc}); {hint}")
    try:
        urllib.request.urlopen(index.rstrip("/") + "/torch/", timeout=10).close()
    except (OSError, ValueError) as exc:
        pytest.skip(f"torch's package index {index} does not answer ({exc}); {hint}")
    return base, index


def _context() -> io.BytesIO:
    """The build context deploy/Dockerfile.dockerignore describes: tracked sources only, no keys."""
    files = subprocess.run(["git", "ls-files", "pyproject.toml", "README.md", "docker-compose.yml", "shared",
                            "services", "deploy"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for f in files:
            if not f.endswith(".key"):
                tar.add(REPO / f, arcname=f)
    buf.seek(0)
    return buf


def _health(spec: dict) -> dict | None:
    def ns(text: str) -> int:
        return int(float(text.rstrip("s")) * 1e9)

    h = spec.get("healthcheck")
    if h is None:  # mid40-sim: a simulated sensor, no bus service to ask
        return None
    # The compose file's own interval: seven checks every 2 s, when each cost 0.4 s of CPU, took a
    # core of the 2-core dev machine and cut the stack to 4.5 Hz (2026-12-13).
    return {"test": h["test"], "interval": ns(h["interval"]), "timeout": ns(h["timeout"]), "retries": int(h["retries"]),
            "start_period": ns(h.get("start_period", "0s"))}


def _farm_rows(db) -> int:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
            return con.execute("SELECT COUNT(*) FROM objects WHERE robot = 'robot1'").fetchone()[0]
    except sqlite3.OperationalError:  # not created yet
        return 0


@pytest.mark.timeout(3600)
def test_image_builds_and_the_sim_profile_delivers_objects_to_the_farm_over_tls(engine, build_inputs, tmp_path):
    import yaml

    from services.stack.graph import load_graph

    engine.images.build(fileobj=_context(), custom_context=True, dockerfile="deploy/Dockerfile", tag=TAG, rm=True,
                        buildargs=BUILD_ARGS, network_mode=BUILD_NETWORK)
    specs = yaml.safe_load(COMPOSE.read_text())["services"]
    router_port, tls_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    certs = make_certs(tmp_path / "certs")  # the router's and the farm's, as deploy/README.md makes them
    # The router listens as the file says by default: plain TCP for the robot, mTLS on 7448 for the farm.
    nodes = load_graph(COMPOSE, ["sim"], env={"CABBAGE_MID40_PORT": str(free_port(socket.SOCK_DGRAM))})
    net = engine.networks.create(f"cabbage-test-{uuid.uuid4().hex[:8]}")
    containers = []
    try:
        router = None
        for node in nodes:  # dependency order: router first
            spec, env = specs[node.name], dict(node.env)
            host_net = spec.get("network_mode") == "host"
            if node.name == "lidar-sim":  # on the host's network: the router's published port
                assert host_net and env["CABBAGE_ZENOH_CONNECT"] == "tcp/127.0.0.1:7447", (spec, env)
                env["CABBAGE_ZENOH_CONNECT"] = f"tcp/127.0.0.1:{router_port}"
            if node.name == "router":
                assert "127.0.0.1:7447:7447" in spec["ports"] and "7448:7448" in spec["ports"], spec["ports"]
                assert "./deploy/certs:/app/deploy/certs:ro" in spec["volumes"], spec["volumes"]
            c = engine.containers.create(
                TAG, node.command, name=f"{net.name}-{node.name}", environment=env, detach=True,
                healthcheck=_health(spec), init=True,
                ipc_mode="shareable" if router is None else f"container:{router.id}",
                shm_size=spec.get("shm_size"),
                ports={"7447/tcp": ("127.0.0.1", router_port), "7448/tcp": tls_port} if node.name == "router" else None,
                volumes={str(certs): {"bind": "/app/deploy/certs", "mode": "ro"}} if node.name == "router" else None,
                network_mode="host" if host_net else None,
                restart_policy={"Name": spec["restart"]} if spec.get("restart") else None)
            containers.append(c)  # removed at the end even if what follows fails
            if not host_net:
                net.connect(c, aliases=[node.name])
            c.start()
            router = router or c
        deadline = time.monotonic() + 300
        while True:
            states = {}
            for c in containers:
                c.reload()
                states[c.name] = c.attrs["State"].get("Health", {}).get("Status", c.status)
            if all(s in ("healthy", "running") for s in states.values()) and \
                    sum(s == "healthy" for s in states.values()) == len(states) - 1:  # all but mid40-sim
                break
            assert time.monotonic() < deadline, f"not all healthy after 300 s: {states}"
            assert all(c.status == "running" for c in containers), \
                {c.name: c.logs(tail=20).decode(errors="replace") for c in containers if c.status != "running"}
            time.sleep(2)
        fusion = next(c for c in containers if c.name.endswith("-fusion-sim"))
        rc, out = fusion.exec_run(["python", "-c", COUNT_OBJECTS, "10"])
        assert rc == 0, out.decode(errors="replace")
        frames, objects = map(int, out.split())
        print(f"sim profile in containers: {frames} Objects messages with {objects} objects in 10 s")
        assert frames >= 50 and objects > 0, f"{frames} Objects messages with {objects} objects in 10 s"

        # The farm, on the host, through the router's published TLS port with its certificate.
        db, log = tmp_path / "farm.sqlite", tmp_path / "farm.log"
        with open(log, "wb") as out:
            farm = subprocess.Popen(
                [sys.executable, "-m", "shared.cli", "farm", "--connect", f"tls/127.0.0.1:{tls_port}",
                 "--ca", str(certs / "ca.pem"), "--cert", str(certs / "farm.pem"), "--key", str(certs / "farm.key"),
                 "--db", str(db), "--no-live", "--refresh", "0.5"],
                cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=out, stderr=subprocess.STDOUT)
        try:
            filed = wait_for(lambda: _farm_rows(db) >= 100, 30, 0.5)
        finally:
            farm.send_signal(signal.SIGTERM)
            try:
                rc = farm.wait(15)
            except subprocess.TimeoutExpired:
                farm.kill()
                farm.wait()
                rc = "no exit 15 s after SIGTERM"
        print(f"the farm over TLS filed {_farm_rows(db)} objects of robot1")
        assert filed, log.read_text()
        assert rc == 0, log.read_text()

        # The file's restart policy: the detector's process killed, the engine starts it again and
        # the objects resume within 5 s; nothing else restarts.
        arrivals: list[float] = []
        settings = ServiceSettings(zenoh_mode="client", zenoh_connect=[f"tcp/127.0.0.1:{router_port}"], zenoh_listen=[])
        with ZenohBus.open(settings) as bus:
            bus.subscribe(keys.all_objects(), Objects, lambda m: arrivals.append(time.monotonic()), mode="fifo")
            assert wait_for(lambda: len(arrivals) >= 5, 10), "the host sees no objects through the published port"
            detector = next(c for c in containers if c.name.endswith("-detector"))
            t_kill = time.monotonic()
            # detached: the container's end takes the killer with it, so its own exit status is no news
            detector.exec_run(["python", "-c", KILL_SERVICE], detach=True)

            def restarted() -> bool:
                detector.reload()
                return detector.attrs["RestartCount"] >= 1 and detector.status == "running"

            assert wait_for(restarted, 10, 0.05), detector.attrs["State"]
            t_restart = time.monotonic() + 0.5  # whatever the old process had in flight has landed by then
            assert wait_for(lambda: arrivals[-1] > t_restart, 20, 0.05), detector.logs(tail=20).decode(errors="replace")
            resumed = next(t for t in arrivals if t > t_restart) - t_kill
        print(f"detector killed: the engine restarted it, objects resumed {resumed:.1f} s after the kill")
        for c in containers:
            c.reload()
        assert {c.name: c.attrs["RestartCount"] for c in containers if c is not detector} == \
            {c.name: 0 for c in containers if c is not detector}
        assert resumed <= 5.0, f"objects resumed {resumed:.1f} s after the detector was killed"
    finally:
        left = []
        for c in reversed(containers):
            try:
                c.remove(force=True)
            except docker.errors.DockerException as exc:
                left.append(f"{c.name}: {exc}")
        try:
            net.remove()
        except docker.errors.DockerException as exc:
            left.append(f"{net.name}: {exc}")
        if left:
            print("not cleaned up:", "; ".join(left))
