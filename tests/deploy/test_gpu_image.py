"""The gpu profile's image, cabbage-perception:gpu (a CUDA torch), where it has been built.

The tests do not build it: it is 5.9 GB (torch 2.13.0 from PyPI is a CUDA 13.0 build), so they
skip, saying how to build it, where the image is not there (`CABBAGE_GPU_IMAGE` names another
tag). With it:

- its torch is the Dockerfile's version and a CUDA build;
- where the engine has no NVIDIA runtime, the detector with detector-gpu's settings refuses to
  start with the reason and the way out (and exits, for the restart policy to count);
- the detector from that image, with detector-gpu's command and settings, joins the simulated
  stack (`cabbage up --profile sim --scale detector=0`, processes on this host) and objects flow:
  on `cuda:0` where the engine has the NVIDIA runtime, on the CPU (`CABBAGE_DEVICE=cpu`) elsewhere.
"""

from __future__ import annotations

import os
import time

import pytest
import yaml

from services.stack.graph import load_graph
from shared import keys
from shared.schemas import Status
from shared.testing import REPO
from tests.e2e.conftest import Stack

docker = pytest.importorskip("docker", reason="the docker SDK is not installed (`pip install docker`)")

pytestmark = pytest.mark.slow

GPU_IMAGE = os.environ.get("CABBAGE_GPU_IMAGE", "cabbage-perception:gpu")
BUILD = ("docker build -f deploy/Dockerfile --build-arg TORCH_VARIANT=cuda "
         f"--build-arg TORCH_INDEX=https://pypi.org/simple -t {GPU_IMAGE} .")


def _dockerfile_torch() -> str:
    line = next(x for x in (REPO / "deploy" / "Dockerfile").read_text().splitlines()
                if x.startswith("ARG TORCH_VERSION="))
    return line.split("=", 1)[1].strip()


@pytest.fixture(scope="module")
def gpu_image(engine) -> str:
    try:
        engine.images.get(GPU_IMAGE)
    except docker.errors.ImageNotFound:
        pytest.skip(f"{GPU_IMAGE} is not built here (5.9 GB; from the repository root: {BUILD})")
    return GPU_IMAGE


@pytest.fixture(scope="module")
def nvidia(engine) -> bool:
    """Whether the engine can give a container a GPU (the NVIDIA Container Toolkit's runtime)."""
    return "nvidia" in (engine.info().get("Runtimes") or {})


def _detector_gpu() -> tuple[list[str], dict[str, str]]:
    node = next(n for n in load_graph(REPO / "docker-compose.yml", ["sim", "gpu"], env={})
                if n.name == "detector-gpu")
    return node.command, dict(node.env)


def _run(engine, image: str, command, **kw) -> tuple[int, str]:
    c = engine.containers.run(image, command, detach=True, **kw)
    try:
        rc = c.wait(timeout=120)["StatusCode"]
        return rc, c.logs().decode(errors="replace")
    finally:
        c.remove(force=True)


def test_the_gpu_image_holds_the_dockerfiles_torch_as_a_cuda_build(engine, gpu_image):
    rc, out = _run(engine, gpu_image, ["python", "-c", "import torch; print(torch.__version__, torch.version.cuda)"])
    assert rc == 0, out
    version, cuda = out.split()[-2:]
    print(f"{gpu_image}: torch {version}, CUDA {cuda}")
    assert version.split("+")[0] == _dockerfile_torch() and cuda != "None", out


def test_without_a_gpu_the_gpu_detector_says_why_and_exits(engine, gpu_image, nvidia):
    if nvidia:
        pytest.skip("this engine has the NVIDIA runtime: the detector runs on the GPU (the next test)")
    command, env = _detector_gpu()
    # a peer of its own: the service opens its session before it loads the model, and a client
    # would wait a minute for a router first
    env.update(CABBAGE_ZENOH_MODE="peer", CABBAGE_ZENOH_CONNECT="", CABBAGE_ZENOH_LISTEN="tcp/127.0.0.1:0")
    rc, out = _run(engine, gpu_image, command, environment=env)
    assert rc != 0, out
    assert ("CABBAGE_DEVICE=cuda:0, but Found no NVIDIA driver on your system (this torch is built for CUDA"
            in out), out
    assert "NVIDIA Container Toolkit" in out and "or set CABBAGE_DEVICE=cpu" in out, out


@pytest.mark.timeout(600)
def test_the_gpu_images_detector_serves_the_sim_stack(engine, gpu_image, nvidia, tmp_path):
    command, env = _detector_gpu()
    device = env["CABBAGE_DEVICE"] if nvidia else "cpu"
    stack = Stack(tmp_path, ("detector=0",))  # the processes of the sim profile, no detector among them
    c = None
    try:
        assert stack.wait_objects(1) is None, "objects without a detector"
        env.update(CABBAGE_DEVICE=device, CABBAGE_ZENOH_CONNECT=f"tcp/127.0.0.1:{stack.port}")
        gpu = [docker.types.DeviceRequest(driver="nvidia", count=1, capabilities=[["gpu"]])] if nvidia else None
        # the host's network (the router's port on the loopback) and IPC namespace, and the compose
        # file's capabilities (IPC_LOCK alone: Zenoh's shared memory from the camera process;
        # deploy/README.md, "Shared memory" and "Privileges")
        spec = yaml.safe_load((REPO / "docker-compose.yml").read_text())["services"]["detector-gpu"]
        assert spec["cap_add"] == ["IPC_LOCK"] and spec["cap_drop"] == ["ALL"], spec
        c = engine.containers.run(gpu_image, command, environment=env, detach=True, network_mode="host",
                                  ipc_mode="host", cap_add=spec["cap_add"], cap_drop=spec["cap_drop"],
                                  security_opt=spec["security_opt"], init=True, device_requests=gpu)
        waited = stack.wait_objects(120)
        assert waited is not None, c.logs(tail=30).decode(errors="replace") + stack.logs()
        n0 = len(stack.observer.frame_times)
        time.sleep(10)
        rate = (len(stack.observer.frame_times) - n0) / 10
        status = {s.instance: s for _, s in stack.bus.get(keys.service_status(stack.robot, "detector"), Status,
                                                              timeout=2.0)}
        assert set(status) == {"gpu"}, status  # detector-gpu's CABBAGE_INSTANCE, the only detector
        info, infer = status["gpu"].info, status["gpu"].latency_ms.get("infer", {})
        print(f"{gpu_image}'s detector on {device}: first objects {waited:.1f} s after its start, then "
              f"{rate:.1f} Objects messages a second; infer p50 {infer.get('p50', float('nan')):.0f} ms")
        assert (info["backend"], info["device"]) == ("torch", device), info
        assert rate >= 2, f"{rate:.1f} Objects messages a second from the gpu image's detector"
    finally:
        if c is not None:
            logs = c.logs(tail=10).decode(errors="replace")
            c.remove(force=True)
            print(logs)
        stack.close()
