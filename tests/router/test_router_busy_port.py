"""A router whose listen address is taken says so in one line naming it, before Zenoh's own
refusal (which names a temporary file); a port left in TIME_WAIT or free is not in the way."""

import socket
import subprocess
import sys

from services.router.cli import busy_listen_endpoints
from shared.testing import REPO, free_port, peer_env


def test_a_taken_port_is_found_and_a_free_one_is_not():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        free = free_port()
        eps = [f"tcp/127.0.0.1:{taken}", f"tls/0.0.0.0:{taken}", f"tcp/127.0.0.1:{free}", "tcp/127.0.0.1:0",
               f"tcp/127.0.0.1:{taken}?so_rcvbuf=65000", f"udp/127.0.0.1:{taken}"]
        assert busy_listen_endpoints(eps) == [eps[0], eps[1], eps[4]]


def test_the_router_process_refuses_a_taken_port_in_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        env = peer_env(CABBAGE_ZENOH_LISTEN=f"tcp/127.0.0.1:{port}")
        out = subprocess.run([sys.executable, "-m", "services.router", "--config", "deploy/zenoh/router.json5"],
                             check=False, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().splitlines() == [
        (f"router: deploy/zenoh/router.json5: cannot listen on tcp/127.0.0.1:{port}: the address is in use "
        "(another router or stack runs on this host: stop it, or start this one with other endpoints, "
        "e.g. `cabbage up --free-ports`)")], out.stderr
