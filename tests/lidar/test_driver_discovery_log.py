"""While no sensor is found, the driver says what it waits for and what it heard instead (real UDP)."""

import logging
import socket

from services.lidar.driver import DriverConfig, LivoxDriver
from services.lidar.virtual import VirtualConfig, VirtualMid40
from shared.service import wait_for
from shared.testing import free_port


def _messages(caplog):
    return [r.getMessage() for r in caplog.records if r.name == "cabbage.lidar.driver"]


def test_a_broadcast_code_that_matches_no_sensor_names_the_sensors_heard(caplog):
    caplog.set_level(logging.INFO, logger="cabbage.lidar.driver")
    port = free_port(socket.SOCK_DGRAM)
    vcfg = VirtualConfig(broadcast_code="3GGDJ6K00100001", discovery_addr=("127.0.0.1", port),
                         broadcast_interval_s=0.1)
    dcfg = DriverConfig(broadcast_code="0TFDG3U99101431", discovery_port=port, bind_ip="127.0.0.1",
                        silence_log_s=0.5)
    with VirtualMid40(vcfg), LivoxDriver(dcfg) as drv:
        assert wait_for(lambda: any("no Livox found" in m for m in _messages(caplog)), 5), _messages(caplog)
        assert drv.state == "discovering" and drv.counters["other_device"] >= 2
    msgs = _messages(caplog)
    assert msgs[0] == (f"waiting for a Livox broadcast on UDP 127.0.0.1:{port}, broadcast code 0TFDG3U99101431 "
                       "(CABBAGE_BROADCAST_CODE)")
    ignoring = [m for m in msgs if m.startswith("ignoring")]
    assert ignoring == [("ignoring Livox 3GGDJ6K00100001 at 127.0.0.1: not broadcast code 0TFDG3U99101431 "
                         "(CABBAGE_BROADCAST_CODE)")]  # once, however often it broadcasts
    silent = next(m for m in msgs if "no Livox found" in m)
    assert silent.endswith("heard only other sensors: 3GGDJ6K00100001 at 127.0.0.1"), silent


def test_silence_is_repeated_while_nothing_broadcasts(caplog):
    caplog.set_level(logging.INFO, logger="cabbage.lidar.driver")
    port = free_port(socket.SOCK_DGRAM)
    with LivoxDriver(DriverConfig(discovery_port=port, bind_ip="127.0.0.1", silence_log_s=0.3)):
        assert wait_for(lambda: sum("no Livox found" in m for m in _messages(caplog)) >= 2, 5), _messages(caplog)
    silent = [m for m in _messages(caplog) if "no Livox found" in m]
    assert f"UDP 127.0.0.1:{port}, any sensor; heard no broadcast at all" in silent[0], silent


def test_an_unanswered_handshake_says_where_the_sensor_was_asked_to_answer(caplog):
    caplog.set_level(logging.INFO, logger="cabbage.lidar.driver")
    silent = free_port(socket.SOCK_DGRAM)  # nothing answers there
    cfg = DriverConfig(device_ip="127.0.0.1", device_cmd_port=silent, bind_ip="127.0.0.1", silence_log_s=0.0)
    with LivoxDriver(cfg) as drv:
        assert wait_for(lambda: any("lost: no answer to the handshake" in m for m in _messages(caplog)), 5)
        ports = f"command port {drv.cmd_port}, data port {drv.data_port}"
    lost = next(m for m in _messages(caplog) if "no answer to the handshake" in m)
    assert f"which asked the sensor to answer 127.0.0.1, {ports} (a wrong CABBAGE_DEVICE_IP, a firewall" in lost, lost


def test_a_command_line_has_its_options_named_instead_of_the_variables(caplog):
    caplog.set_level(logging.INFO, logger="cabbage.lidar.driver")
    port = free_port(socket.SOCK_DGRAM)
    cfg = DriverConfig(broadcast_code="0TFDG3U99101431", discovery_port=port, bind_ip="127.0.0.1",
                       names={"broadcast_code": "--code"})
    with LivoxDriver(cfg):
        pass
    assert _messages(caplog)[0].endswith("broadcast code 0TFDG3U99101431 (--code)"), _messages(caplog)


def test_a_sensor_still_booting_is_news_before_it_is_a_warning(caplog):
    """A Mid-40 switched on with the robot (or the simulator's, building its field) answers after a
    few seconds: unanswered handshakes before the first connection are logged as news for
    silence_log_s, then as the warning that names the suspects."""
    caplog.set_level(logging.INFO, logger="cabbage.lidar.driver")
    silent = free_port(socket.SOCK_DGRAM)
    cfg = DriverConfig(device_ip="127.0.0.1", device_cmd_port=silent, bind_ip="127.0.0.1", silence_log_s=2.0,
                       ack_timeout_s=0.25)  # handshakes time out after 1 s: at 1 s (news), then 2.5 s
    with LivoxDriver(cfg) as drv:
        assert wait_for(lambda: any(r.levelno == logging.WARNING for r in caplog.records), 8), _messages(caplog)
        assert drv.counters["handshake_timeouts"] >= 2
    records = [r for r in caplog.records if r.name == "cabbage.lidar.driver"]
    first_warning = next(i for i, r in enumerate(records) if r.levelno == logging.WARNING)
    booting = [r for r in records[:first_warning] if "no answer to the handshake yet" in r.getMessage()]
    assert booting and all(r.levelno == logging.INFO for r in booting), [r.getMessage() for r in records]
    assert "lost: no answer to the handshake" in records[first_warning].getMessage()
