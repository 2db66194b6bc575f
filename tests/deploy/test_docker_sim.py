"""Where a Docker engine answers: build the image with the docker SDK and run the sim profile.

Skipped, saying why, where the docker SDK is not installed, no engine answers, or the base image or
torch's index is out of reach. The graph (commands, settings, order) is read with the same loader as
`cabbage up` from docker-compose.yml; containers get the compose file's healthchecks, IPC namespace,
CPU weights and networking: mid40-sim and lidar-sim on the host's network, the virtual sensor on its loopback,
lidar-sim reaching the router through the port the router publishes on 127.0.0.1. Two ports differ
from the file's, so the test does not collide with a stack already running on the host: the
router's published ports (free, 7447 and 7448 in the file) and the sensor's command port
(CABBAGE_MID40_PORT, free, 65000 by default). The router gets certificates from deploy/make-certs.sh
mounted where the file mounts deploy/certs, and a farm on the host files the objects it receives
through the TLS port. Last, the detector's process is killed: the engine restarts it by the file's
restart policy, objects resume within 5 s and no other container restarts.
"""

from __future__ import annotations

import socket
import time
import uuid

import pytest

from shared.testing import REPO, free_port
from tests.deploy.dockerkit import ObjectsWatch, farm_files_objects, kill_detector_and_time_resume
from tests.router.helpers import make_certs

docker = pytest.importorskip("docker", reason="the docker SDK is not installed (`pip install docker`)")

COMPOSE = REPO / "docker-compose.yml"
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


@pytest.mark.timeout(3600)
def test_image_builds_and_the_sim_profile_delivers_objects_to_the_farm_over_tls(engine, image, tmp_path):
    import yaml

    from services.stack.graph import load_graph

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
                # the router's three files, never the CA's or the farm's key
                mounts = {f"./deploy/certs/{f}:/app/deploy/certs/{f}:ro" for f in ("ca.pem", "router.pem", "router.key")}
                assert set(spec["volumes"]) == mounts, spec["volumes"]
            c = engine.containers.create(
                image, node.command, name=f"{net.name}-{node.name}", environment=env, detach=True,
                healthcheck=_health(spec), init=True,
                ipc_mode="shareable" if router is None else f"container:{router.id}",
                shm_size=spec.get("shm_size"), cpu_shares=spec.get("cpu_shares"), cap_add=spec.get("cap_add"),
                cap_drop=spec.get("cap_drop"), security_opt=spec.get("security_opt"),
                ports={"7447/tcp": ("127.0.0.1", router_port), "7448/tcp": tls_port} if node.name == "router" else None,
                volumes={str(certs / f): {"bind": f"/app/deploy/certs/{f}", "mode": "ro"}
                         for f in ("ca.pem", "router.pem", "router.key")} if node.name == "router" else None,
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
        print(f"the farm over TLS filed {farm_files_objects(tls_port, certs, tmp_path)} objects of robot1")

        # The file's restart policy: the detector's process killed, the engine starts it again and
        # the objects resume within 5 s; nothing else restarts.
        detector = next(c for c in containers if c.name.endswith("-detector"))
        with ObjectsWatch(router_port) as watch:
            resumed = kill_detector_and_time_resume(detector, watch)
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
