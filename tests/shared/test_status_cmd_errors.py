"""``cabbage status`` says why it found nothing: no endpoint, nothing answering, or nobody behind the
router; and a router that is not there is given up on in seconds, not a service's minute."""

import json
import re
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
    port = free_port()
    env = peer_env(connect_ports=(port,), CABBAGE_ZENOH_MODE="client", CABBAGE_ZENOH_LISTEN="")
    out, took = _status(env)
    # exit 1, nothing answers, as in peer mode; it was 2 with Zenoh's Rust error
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stdout + out.stderr
    assert re.search(rf"nothing answers at tcp/127.0.0.1:{port} \(CABBAGE_ZENOH_CONNECT; a client gave up after "
                     r"(4\.9|5\.\d) s\); is the robot's router up", out.stdout), out.stdout
    assert 4.5 < took < 30, took  # at least 5 s, as --help says; the services' default wait is 60 s
    js, _ = _status(env, "--json")
    assert js.returncode == 1 and json.loads(js.stdout) == [], js.stdout  # --json stays JSON


def test_a_healthcheck_without_its_router_answers_within_its_own_time():
    env = peer_env(connect_ports=(free_port(),), CABBAGE_ZENOH_MODE="client", CABBAGE_ZENOH_LISTEN="")
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "shared.healthcheck", "lidar", "--timeout", "1"], check=False,
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    assert out.returncode == 1 and out.stdout.startswith("unhealthy: cabbage/robot1/lidar/0/status: cannot open"), \
        out.stdout + out.stderr
    assert took < 20, took  # compose kills a check after 5 s; the services' own wait for a router is 60 s


def test_the_table_says_what_each_service_refused_last_and_why():
    """The counters say how often; the lines under the table say what and why (info.last_errors)."""
    from services.sync.service import SyncSettings, main
    from shared import keys
    from tests.shared.badinput import bad_payloads, running
    from tests.sync.test_sync_service import cloud, image

    st = SyncSettings(robot="rs", cam="c0", lidar="l0", mode="window", window_ms=20)
    k_img = keys.image("rs", "c0")
    with running("sync", st, main) as h:
        payload, enc, reason = bad_payloads(image(60, seq=1), cloud(0))["truncated msgpack"]
        h.send(k_img, payload, enc)
        h.wait_counter("image.malformed", 1)
        port = int(h.svc.settings.zenoh_listen[0].rsplit(":", 1)[1])
        out, _ = _status(dict(peer_env(connect_ports=(port,)), COLUMNS="250"), "--robot", "rs")
        narrow, _ = _status(dict(peer_env(connect_ports=(port,)), COLUMNS="80"), "--robot", "rs")
    assert out.returncode == 0, out.stdout + out.stderr
    # 80 columns (ssh, a pipe): each counter on a line of its own, whole, not cut to "image.malfo…"
    assert "…" not in narrow.stdout and "image.malformed=1" in narrow.stdout, narrow.stdout
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("rs/sync/0 image.malformed: ")), None)
    assert line is not None and f"{k_img}: " in line and reason in line, out.stdout
