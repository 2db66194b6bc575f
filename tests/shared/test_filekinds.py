"""A command given the wrong kind of --config file says which kind it got and which it wants."""

from __future__ import annotations

import subprocess
import sys

import pytest

from shared.filekinds import guess, wrong_kind
from shared.settings import ServiceSettings, SettingsError, load
from shared.testing import REPO

SETTINGS = "robot: robot7\nzenoh_connect: tcp/127.0.0.1:7447\nlog_level: DEBUG\n"
SIM = "seed: 3\nfield:\n  rows: 2\nrobot:\n  speed_mps: 0.3\n"


@pytest.fixture
def files(tmp_path):
    (tmp_path / "settings.yaml").write_text(SETTINGS)
    (tmp_path / "sim.yaml").write_text(SIM)
    (tmp_path / "zenoh.json").write_text('{"mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:7447"]}}')
    (tmp_path / "zenoh.yaml").write_text("mode: client\nscouting:\n  multicast:\n    enabled: false\n")
    (tmp_path / "other.yaml").write_text("- a list\n")
    return tmp_path


def test_each_kind_is_told_apart(files):
    for f in ("client.json5", "farm.json5", "router.json5"):
        assert guess(REPO / "deploy" / "zenoh" / f) == "zenoh", f
    assert guess(files / "settings.yaml") == "settings"
    assert guess(files / "sim.yaml") == "sim"  # robot is a mapping there, a name in the settings
    assert guess(files / "zenoh.json") == "zenoh"
    assert guess(files / "zenoh.yaml") == "zenoh"  # Zenoh reads YAML too
    assert guess(files / "other.yaml") is None and guess(files / "missing.yaml") is None
    # sync's own `mode` is no Zenoh mode: a sync settings file with a typo gets no hint of another kind
    (files / "sync.yaml").write_text("mode: window\nwindw_ms: 75\n")
    assert guess(files / "sync.yaml") is None
    assert wrong_kind(files / "settings.yaml", "settings") == "" and wrong_kind(files / "other.yaml", "sim") == ""


def test_a_service_given_a_zenoh_or_a_simulator_file_says_so(files):
    with pytest.raises(SettingsError, match=r"looks like a Zenoh JSON5 config.*CABBAGE_ZENOH_CONFIG; this command "
                                            r"wants a service's settings YAML"):
        load(ServiceSettings, str(REPO / "deploy" / "zenoh" / "client.json5"))  # JSON5 comments: not YAML
    with pytest.raises(SettingsError, match=r"unknown setting 'connect'.*looks like a Zenoh JSON5 config"):
        load(ServiceSettings, str(files / "zenoh.json"))  # plain JSON is YAML: its keys are no settings
    with pytest.raises(SettingsError, match=r"unknown setting 'seed'.*looks like a simulator config YAML"):
        load(ServiceSettings, str(files / "sim.yaml"))
    # an unknown --set is no sign of the file's kind
    with pytest.raises(SettingsError) as err:
        load(ServiceSettings, str(files / "settings.yaml"), no_such_setting=1)
    assert "given by --set" in str(err.value) and "looks like" not in str(err.value), err.value
    out = subprocess.run([sys.executable, "-m", "services.sync", "--config", str(REPO / "deploy/zenoh/router.json5")],
                         cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2 and "looks like a Zenoh JSON5 config" in out.stderr, out.stderr


def test_the_router_and_the_farm_given_a_settings_file_say_so(files):
    from services.farm.service import FarmConfigError, FarmOptions, zenoh_config
    from services.router.service import RouterConfigError, load_router_config

    with pytest.raises(RouterConfigError, match=r"unknown field `robot`.*looks like a service's settings YAML.*"
                                                r"this command wants a Zenoh JSON5 config"):
        load_router_config(files / "settings.yaml")
    with pytest.raises(FarmConfigError, match=r"looks like a service's settings YAML"):
        zenoh_config(FarmOptions(connect=["tls/127.0.0.1:7448"], config=str(files / "settings.yaml")))


def test_the_simulator_given_another_kind_says_so(files, tmp_path):
    from services.sim.camera import parse_sim_url
    from services.sim.errors import SimConfigError

    with pytest.raises(SimConfigError, match=r"looks like a service's settings YAML.*wants a simulator config YAML"):
        parse_sim_url(f"sim://field?config={files / 'settings.yaml'}")
    out = subprocess.run([sys.executable, "-m", "shared.cli", "fusion", "sim-calib", "--config",
                          str(REPO / "deploy/zenoh/router.json5"), "--out", str(tmp_path / "calib")],
                         cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2 and "looks like a Zenoh JSON5 config" in out.stderr, out.stderr
    assert "wants a simulator config YAML" in out.stderr, out.stderr
