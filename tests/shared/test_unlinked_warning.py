"""A service whose connect endpoints answer nothing says so while it lasts (a real process)."""

import time

from shared import keys
from shared.bus import ZenohBus, connect_endpoints
from shared.schemas import Status
from shared.service import wait_for
from shared.settings import ServiceSettings
from shared.testing import REPO, free_port, peer_env, peer_settings, spawn, terminate

WARNING = "connected to nothing: no router or peer answers at tcp/127.0.0.1:{port} (CABBAGE_ZENOH_CONNECT)"


def test_warning_repeats_until_something_answers_then_stops(tmp_path):
    port = free_port()
    log = tmp_path / "sync.log"
    proc = spawn(["-m", "services.sync"], peer_env(connect_ports=(port,), CABBAGE_ROBOT="unlinked",
                                                 CABBAGE_STATUS_PERIOD_S="0.3"), log)
    warning = WARNING.format(port=port)
    try:
        assert wait_for(lambda: log.read_text().count(warning) >= 2, 15), log.read_text()
        with ZenohBus.open(peer_settings(listen_port=port)) as bus:
            # linked: the service answers through the port it was told, and stops warning
            assert wait_for(lambda: bus.get(keys.status("unlinked", "sync", "0"), Status, timeout=0.5), 15), \
                log.read_text()
            n = log.read_text().count(warning)
            time.sleep(1.5)  # five rate lines
            assert log.read_text().count(warning) == n, log.read_text()
        assert terminate(proc)[0] == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_peer_that_only_listens_is_not_warned_about(tmp_path):
    log = tmp_path / "sync.log"
    proc = spawn(["-m", "services.sync"], peer_env(CABBAGE_ROBOT="unlinked2", CABBAGE_STATUS_PERIOD_S="0.3"), log)
    try:
        assert wait_for(lambda: log.read_text().count("sync/0: idle") >= 10, 15), log.read_text()
        assert "connected to nothing" not in log.read_text()
        assert terminate(proc)[0] == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_endpoints_of_a_zenoh_config_file_are_the_ones_expected():
    st = ServiceSettings(zenoh_config=str(REPO / "deploy/zenoh/client.json5"))
    assert connect_endpoints(st) == ["tcp/router:7447", "tcp/127.0.0.1:7447"]
    assert connect_endpoints(ServiceSettings(zenoh_connect=["tcp/10.0.0.2:7447"])) == ["tcp/10.0.0.2:7447"]
