import pytest

from shared import keys
from shared.settings import ConfigFileError, ServiceSettings, load


def test_keys_follow_the_table():
    assert keys.image("r1", "cam0") == "cabbage/r1/camera/cam0/image"
    assert keys.cloud("r1", "mid40") == "cabbage/r1/lidar/mid40/cloud"
    assert keys.clock("r1", "mid40") == "cabbage/r1/lidar/mid40/clock"
    assert keys.frame("r1", "cam0") == "cabbage/r1/sync/cam0/frame"
    assert keys.detections("r1", "cam0") == "cabbage/r1/detector/cam0/detections"
    assert keys.objects("r1", "cam0") == "cabbage/r1/fusion/cam0/objects"
    assert keys.alive("r1", "lidar", "0") == "cabbage/r1/alive/lidar/0"
    assert keys.status("r1", "lidar", "0") == "cabbage/r1/lidar/0/status"
    assert keys.parse_alive("cabbage/r1/alive/lidar/0") == ("r1", "lidar", "0")
    assert keys.service_alive("r1", "detector") == "cabbage/r1/alive/detector/*"
    assert keys.service_status("r1", "detector") == "cabbage/r1/detector/*/status"


@pytest.mark.parametrize("bad", ["a/b", "*", "", "x y", "**"])
def test_bad_key_segments_are_refused(bad):
    with pytest.raises(ValueError):
        keys.image("r1", bad)


def test_settings_env_yaml_and_overrides(tmp_path, monkeypatch):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("robot: fromyaml\ninstance: yaml-inst\nzenoh_connect: [tcp/1.2.3.4:7447]\n")
    monkeypatch.setenv("CABBAGE_INSTANCE", "fromenv")
    monkeypatch.setenv("CABBAGE_ZENOH_LISTEN", "tcp/127.0.0.1:1,tcp/127.0.0.1:2")
    s = load(ServiceSettings, str(cfg), log_level="DEBUG")
    assert s.robot == "fromyaml"  # YAML over default
    assert s.instance == "fromenv"  # env over YAML
    assert s.log_level == "DEBUG"  # override over all
    assert s.zenoh_connect == ["tcp/1.2.3.4:7447"]
    assert s.zenoh_listen == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert s.zenoh_multicast is False


def test_bad_settings_file_names_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("- a list\n- not a map\n")
    with pytest.raises(ConfigFileError, match="bad.yaml"):
        load(ServiceSettings, str(bad))
    with pytest.raises(ConfigFileError, match="missing.yaml"):
        load(ServiceSettings, str(tmp_path / "missing.yaml"))
