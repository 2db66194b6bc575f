"""Real certificates, the real router config with test ports, and a router process, for tests."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from shared.bus import ZenohBus
from shared.testing import REPO, free_port, peer_env, spawn

DEPLOY = REPO / "deploy"


def make_certs(out: Path, *hosts: str, reuse_ca_from: Path | None = None, **env: str) -> Path:
    """Run deploy/make-certs.sh into ``out`` (optionally signing with an existing CA)."""
    out.mkdir(parents=True, exist_ok=True)
    if reuse_ca_from is not None:
        for name in ("ca.pem", "ca.key"):
            (out / name).write_bytes((reuse_ca_from / name).read_bytes())
    subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(out), *hosts], check=True,
                   capture_output=True, env={"PATH": "/usr/bin:/bin", **env})
    return out


def render(name: str, dest: Path, certs: Path, replace: dict[str, str] | None = None) -> Path:
    """deploy/zenoh/<name>.json5 with certificate paths pointed at ``certs`` and ``replace`` applied.

    Every substitution must match, so a change to the deployed file that the tests no longer cover
    fails here instead of silently testing something else.
    """
    text = (DEPLOY / "zenoh" / f"{name}.json5").read_text()
    subs = {'"deploy/certs/': json.dumps(str(certs) + "/")[:-1]}
    subs.update(replace or {})
    for old, new in subs.items():
        assert old in text, f"{old!r} is not in deploy/zenoh/{name}.json5"
        text = text.replace(old, new)
    dest.write_text(text)
    return dest


class RouterProc:
    """The robot router (``python -m services.router``) on free loopback ports."""

    def __init__(self, tmp: Path, certs: Path, robot: str = "r1"):
        # The deployed file as it is, with the two overrides a deployment uses (as compose does).
        self.tcp_port, self.tls_port = free_port(), free_port()
        self.log = tmp / f"router-{robot}.log"
        self._env = peer_env(CABBAGE_ROBOT=robot, CABBAGE_STATUS_PERIOD_S="0.5", CABBAGE_LINKS_PERIOD_S="0.3",
                             CABBAGE_TLS_DIR=str(certs),
                             CABBAGE_ZENOH_LISTEN=f"tcp/127.0.0.1:{self.tcp_port},tls/127.0.0.1:{self.tls_port}")
        self.proc = self._spawn()

    def _spawn(self):
        return spawn(["-m", "services.router", "--config", str(DEPLOY / "zenoh" / "router.json5")],
                     self._env, self.log)

    def restart(self) -> int:
        """Stop (SIGTERM) and start again on the same ports; returns the stop's exit code."""
        rc = self.stop()
        self.proc = self._spawn()
        return rc

    def wait_listening(self, timeout: float = 20.0) -> bool:
        """True once both doors accept TCP connections (the router process is up)."""
        import socket
        import time

        end = time.monotonic() + timeout
        while time.monotonic() < end and self.proc.poll() is None:
            try:
                for port in (self.tcp_port, self.tls_port):
                    socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                return True
            except OSError:
                time.sleep(0.05)
        return False

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                return self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait()


def _client_config(endpoint: str, tls: dict | None = None):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def robot_client(router: RouterProc):
    """A ZenohBus of a robot-side client (plain tcp to the router)."""
    import zenoh

    return ZenohBus(zenoh.open(_client_config(f"tcp/127.0.0.1:{router.tcp_port}")))


def tls_client(router: RouterProc, ca: Path, certs: Path | None = None, name: str = "farm"):
    """A ZenohBus of a TLS client trusting ``ca/ca.pem`` and presenting ``certs/<name>.pem``
    (no client certificate with ``certs=None``)."""
    import zenoh

    tls: dict = {"root_ca_certificate": str(ca / "ca.pem")}
    if certs is not None:
        tls.update(enable_mtls=True, connect_certificate=str(certs / f"{name}.pem"),
                   connect_private_key=str(certs / f"{name}.key"))
    return ZenohBus(zenoh.open(_client_config(f"tls/127.0.0.1:{router.tls_port}", tls)))
