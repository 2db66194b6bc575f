"""Where a Docker engine answers: build the image with the docker SDK and run the sim profile.

Skipped, saying why, where the docker SDK is not installed, no engine answers, or the base image or
torch's index is out of reach. The graph (commands, settings, order) is read with the same loader as
`cabbage up` from docker-compose.yml; containers get the compose file's healthchecks, IPC namespace
and networking: mid40-sim and lidar-sim on the host's network, the virtual sensor on its loopback,
lidar-sim reaching the router through the port the router publishes on 127.0.0.1. Two ports differ
from the file's, so the test does not collide with a stack already running on the host: the
router's published port (free, 7447 in the file) and the sensor's command port (CABBAGE_MID40_PORT,
free, 65000 by default).
"""

from __future__ import annotations

import io
import os
import socket
import subprocess
import tarfile
import time
import urllib.request
import uuid

import pytest

from shared.testing import REPO

docker = pytest.importorskip("docker", reason="the docker SDK is not installed (`pip install docker`)")

COMPOSE = REPO / "docker-compose.yml"
TAG = "cabbage-perception:test"
# Where Docker Hub or PyTorch's wheel index is out of reach (an air-gapped site, a registry mirror):
# build arguments for deploy/Dockerfile as KEY=VALUE words, e.g.
#   CABBAGE_DOCKER_BUILD_ARGS="BASE_IMAGE=mirror.local/python:3.11-slim TORCH_INDEX=http://mirror.local/whl/cpu"
# and the network the build's RUN steps use (CABBAGE_DOCKER_BUILD_NETWORK=host reaches a mirror on the host).
BUILD_ARGS = dict(w.split("=", 1) for w in os.environ.get("CABBAGE_DOCKER_BUILD_ARGS", "").split())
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
    # The compose file's own interval: a check costs ~0.3 s of CPU, and seven of them every 2 s took a
    # core of the 2-core dev machine and cut the stack to 4.5 Hz (2026-12-13). The SDK has no
    # start_interval, so the first verdict comes one interval after the start.
    return {"test": h["test"], "interval": ns(h["interval"]), "timeout": ns(h["timeout"]), "retries": int(h["retries"]),
            "start_period": ns(h.get("start_period", "0s"))}


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.timeout(3600)
def test_image_builds_and_the_sim_profile_delivers_objects(engine, build_inputs):
    import yaml

    from services.stack.graph import load_graph

    engine.images.build(fileobj=_context(), custom_context=True, dockerfile="deploy/Dockerfile", tag=TAG, rm=True,
                        buildargs=BUILD_ARGS, network_mode=BUILD_NETWORK)
    specs = yaml.safe_load(COMPOSE.read_text())["services"]
    router_port = _free_port(socket.SOCK_STREAM)
    nodes = load_graph(COMPOSE, ["sim"], env={"CABBAGE_ROUTER_LISTEN": "tcp/0.0.0.0:7447",
                                              "CABBAGE_MID40_PORT": str(_free_port(socket.SOCK_DGRAM))})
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
                assert "127.0.0.1:7447:7447" in spec["ports"], spec["ports"]
            c = engine.containers.create(
                TAG, node.command, name=f"{net.name}-{node.name}", environment=env, detach=True,
                healthcheck=_health(spec), init=True,
                ipc_mode="shareable" if router is None else f"container:{router.id}",
                shm_size=spec.get("shm_size"),
                ports={"7447/tcp": ("127.0.0.1", router_port)} if node.name == "router" else None,
                network_mode="host" if host_net else None)
            if not host_net:
                net.connect(c, aliases=[node.name])
            c.start()
            containers.append(c)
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
    finally:
        for c in reversed(containers):
            c.remove(force=True)
        net.remove()
