"""The LiDAR data socket's receive buffer: 4 MiB asked for, what the kernel gave reported."""

from __future__ import annotations

import logging
import os
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from services.lidar.driver import RCVBUF_BYTES, DriverConfig, LivoxDriver, grow_receive_buffer
from shared.testing import REPO


class _CappedSocket:
    """A socket whose kernel caps SO_RCVBUF at ``cap`` and refuses SO_RCVBUFFORCE (no CAP_NET_ADMIN)."""

    def __init__(self, cap: int):
        self.cap, self.size = cap, 0

    def setsockopt(self, level, opt, value):
        if opt != socket.SO_RCVBUF:
            raise PermissionError(1, "Operation not permitted")
        self.size = min(value, self.cap)

    def getsockopt(self, level, opt):
        return 2 * self.size if sys.platform.startswith("linux") else self.size  # Linux reports double


def test_a_capped_buffer_is_reported_with_the_fix(caplog):
    with caplog.at_level(logging.WARNING, logger="cabbage.lidar.driver"):
        got = grow_receive_buffer(_CappedSocket(212_992))  # a stock kernel's net.core.rmem_max
    assert got == 212_992
    assert "208 KiB receive buffer of the 4096 KiB asked for" in caplog.text
    assert "sysctl -w net.core.rmem_max=4194304" in caplog.text


def test_a_full_buffer_says_nothing(caplog):
    with caplog.at_level(logging.WARNING, logger="cabbage.lidar.driver"):
        assert grow_receive_buffer(_CappedSocket(1 << 30)) == RCVBUF_BYTES
    assert not caplog.records


def test_the_driver_shows_its_buffer_in_the_status():
    with LivoxDriver(DriverConfig(bind_ip="127.0.0.1", discovery_port=0, device_ip="127.0.0.1")) as drv:
        real = drv._data.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        assert drv.info()["rcvbuf_bytes"] == drv.rcvbuf_bytes
        assert drv.rcvbuf_bytes == (real // 2 if sys.platform.startswith("linux") else real)


@pytest.mark.skipif(not (sys.platform.startswith("linux") and os.geteuid() == 0 and shutil.which("setpriv")),
                    reason="needs root and setpriv to run a process without CAP_NET_ADMIN")
def test_an_unprivileged_process_gets_at_most_rmem_max_and_is_told():
    # The real kernel: past net.core.rmem_max only with CAP_NET_ADMIN (SO_RCVBUFFORCE).
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    code = textwrap.dedent(f"""
        import logging, socket
        logging.basicConfig(level=logging.WARNING)
        from services.lidar.driver import grow_receive_buffer
        print(grow_receive_buffer(socket.socket(socket.AF_INET, socket.SOCK_DGRAM), {2 * rmem_max}))
    """)
    out = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all",
                          "--bounding-set=-all", sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, check=False, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[-1]) == rmem_max
    assert "net.core.rmem_max" in out.stderr
