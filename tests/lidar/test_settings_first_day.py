"""LiDAR settings that could never reach a sensor are refused at start, by their variable."""

import pytest

from services.lidar.service import LidarSettings
from shared import cli
from shared.settings import SettingsError, load


@pytest.mark.parametrize("var, value, reason", [
    ("CABBAGE_DEVICE_IP", "lidar.local", "not an IPv4 address"),  # killed the driver's thread later
    ("CABBAGE_BIND_IP", "fe80::1", "not an IPv4 address"),
    ("CABBAGE_HOST_IP", "192.168.1.500", "not an IPv4 address"),
    ("CABBAGE_DISCOVERY_PORT", "70000", "less than or equal to 65535"),
    ("CABBAGE_DEVICE_CMD_PORT", "0", "greater than or equal to 1"),
    ("CABBAGE_BROADCAST_CODE", "0TFDG3U991014311", "16 characters: a Livox broadcast code has 15, so"),
    ("CABBAGE_BROADCAST_CODE", "0TFDG3U9910143", ("14 characters: a Livox broadcast code has 15, the 14 of the "
                                                 "serial number on its label and then 1 for a Mid-40")),
    ("CABBAGE_BROADCAST_CODE", "123", "3 characters: a Livox broadcast code has 15"),
])
def test_unreachable_sensor_settings_are_refused_by_name(monkeypatch, var, value, reason):
    monkeypatch.setenv(var, value)
    with pytest.raises(SettingsError) as err:
        load(LidarSettings)
    assert str(err.value).startswith(f"{var} ({value!r}): ") and reason in str(err.value), err.value


def test_a_broadcast_code_pasted_with_blanks_is_trimmed(monkeypatch):
    monkeypatch.setenv("CABBAGE_BROADCAST_CODE", " 0TFDG3U99101431\t")
    assert load(LidarSettings).broadcast_code == "0TFDG3U99101431"
    monkeypatch.setenv("CABBAGE_BROADCAST_CODE", "  ")
    assert load(LidarSettings).broadcast_code is None


def test_addresses_that_work(monkeypatch):
    monkeypatch.setenv("CABBAGE_DEVICE_IP", "192.168.1.105")
    monkeypatch.setenv("CABBAGE_HOST_IP", "192.168.1.50")
    st = load(LidarSettings)
    assert (st.device_ip, st.host_ip, st.bind_ip) == ("192.168.1.105", "192.168.1.50", "0.0.0.0")


def test_lidar_record_refuses_a_host_name_for_the_sensor(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["lidar", "record", "/tmp/never.lvx", "--device-ip", "lidar.local"])
    assert exit_.value.code == 2
    assert "argument --device-ip: 'lidar.local': not an IPv4 address" in capsys.readouterr().err
