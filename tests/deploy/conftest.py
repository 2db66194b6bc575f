"""Fixtures of the image tests: the Docker engine and the image, built once per test run.

Where Docker Hub or PyTorch's wheel index is out of reach (an air-gapped site, a registry mirror),
build arguments for deploy/Dockerfile come as KEY=VALUE words, e.g.
  CABBAGE_DOCKER_BUILD_ARGS="BASE_IMAGE=mirror.local/python:3.11-slim TORCH_INDEX=http://mirror.local/whl/cpu"
with the network the build's RUN steps use (CABBAGE_DOCKER_BUILD_NETWORK=host reaches a mirror on
the host).
"""

from __future__ import annotations

import io
import os
import subprocess
import tarfile
import urllib.request

import pytest

from shared.testing import REPO

TAG = "cabbage-perception:test"


def build_args(text: str) -> dict[str, str]:
    bad = [w for w in text.split() if "=" not in w.strip("=")]
    if bad:
        raise ValueError(f"CABBAGE_DOCKER_BUILD_ARGS: {', '.join(map(repr, bad))}: not KEY=VALUE")
    return dict(w.split("=", 1) for w in text.split())


BUILD_ARGS = build_args(os.environ.get("CABBAGE_DOCKER_BUILD_ARGS", ""))
BUILD_NETWORK = os.environ.get("CABBAGE_DOCKER_BUILD_NETWORK") or None

def _docker():
    return pytest.importorskip("docker", reason="the docker SDK is not installed (`pip install docker`)")


@pytest.fixture(scope="session")
def engine():
    docker = _docker()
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


@pytest.fixture(scope="session")
def build_inputs(engine):
    """The base image and torch's index the build will use: skipped, saying so, where either is out
    of reach (a machine without Docker Hub or PyTorch's index; see CABBAGE_DOCKER_BUILD_ARGS)."""
    docker = _docker()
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
    """Tracked sources only, no keys: the files .dockerignore lets through, from git rather than the working tree."""
    files = subprocess.run(["git", "ls-files", "pyproject.toml", "README.md", "docker-compose.yml", "shared",
                            "services", "deploy"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for f in files:
            if not f.endswith(".key"):
                tar.add(REPO / f, arcname=f)
    buf.seek(0)
    return buf


@pytest.fixture(scope="session")
def image(engine, build_inputs) -> str:
    """deploy/Dockerfile built with the docker SDK, once per test run: its tag."""
    engine.images.build(fileobj=_context(), custom_context=True, dockerfile="deploy/Dockerfile", tag=TAG, rm=True,
                        buildargs=BUILD_ARGS, network_mode=BUILD_NETWORK)
    return TAG


