"""``cabbage status`` says why it found nothing: no endpoint, nothing answering, or nobody behind the
router; and a router that is not there is given up on in seconds, not a service's minute."""

import subprocess
import sys
import time

from shared.bus import ZenohBus
from shared.testing import REPO, free_port, peer_env, peer_settings


def _status(env, *args):
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "shared.cli", "status", "--timeout", "1", *args], check=False,
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    return out, time.monotonic() - t0


def test_nothing_answers_at_the_endpoint():
    port = free_port()
    out, _ = _status(peer_env(connect_ports=(port,)))
    assert out.returncode == 1
    assert f"nothing answers at tcp/127.0.0.1:{port} (CABBAGE_ZENOH_CONNECT)" in out.stdout, out.stdout


def test_no_endpoint_at_all():
    out, _ = _status(peer_env())
    assert out.returncode == 1 and "no endpoint to ask; set CABBAGE_ZENOH_CONNECT" in out.stdout, out.stdout


def test_a_peer_answers_but_no_service_is_behind_it():
    port = free_port()
    with ZenohBus.open(peer_settings(listen_port=port)):
        out, _ = _status(peer_env(connect_ports=(port,)), "--robot", "nobody")
    assert out.returncode == 1
    assert f"the router or peer at tcp/127.0.0.1:{port} answered, but no service" in out.stdout, out.stdout


def test_a_client_without_its_router_gives_up_in_seconds():
    env = peer_env(connect_ports=(free_port(),), CABBAGE_ZENOH_MODE="client", CABBAGE_ZENOH_LISTEN="")
    out, took = _status(env)
    assert out.returncode == 2 and "cannot open Zenoh session" in out.stderr, out.stderr
    assert took < 30, took  # the services' default wait is 60 s


def test_a_healthcheck_without_its_router_answers_within_its_own_time():
    env = peer_env(connect_ports=(free_port(),), CABBAGE_ZENOH_MODE="client", CABBAGE_ZENOH_LISTEN="")
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "shared.healthcheck", "lidar", "--timeout", "1"], check=False,
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    assert out.returncode == 1 and out.stdout.startswith("unhealthy: cabbage/robot1/lidar/0/status: cannot open"), \
        out.stdout + out.stderr
    assert took < 20, took  # compose kills a check after 5 s; the services' own wait for a router is 60 s
