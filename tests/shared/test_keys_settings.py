import pytest
from pydantic import Field

from shared import keys
from shared.settings import ConfigFileError, ServiceSettings, SettingsError, load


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


class _Fusionish(ServiceSettings):
    accumulate_frames: int = Field(1, ge=1)
    method: str = "ours"


def test_a_typo_in_the_settings_file_or_in_set_is_refused_with_the_nearest_name(tmp_path):
    cfg = tmp_path / "fusion.yaml"
    cfg.write_text("acumulate_frames: 3\nmehtod: paper\n")
    with pytest.raises(SettingsError) as err:
        load(_Fusionish, str(cfg))
    assert str(err.value) == (f"unknown setting 'acumulate_frames' in {cfg} (did you mean accumulate_frames?); "
                              f"unknown setting 'mehtod' in {cfg} (did you mean method?)")
    with pytest.raises(SettingsError, match=r"unknown setting 'acumulate_frames' given by --set "
                                            r"\(did you mean accumulate_frames\?\)"):
        load(_Fusionish, acumulate_frames="3")
    with pytest.raises(SettingsError, match=r"unknown setting 'zzz' given by --set$"):  # nothing near: no guess
        load(_Fusionish, zzz="3")


def test_a_tool_reading_the_bus_endpoints_from_a_services_file_takes_its_other_keys(tmp_path):
    """`cabbage calib --config fusion.yaml`: the fusion keys are not typos of ServiceSettings."""
    cfg = tmp_path / "fusion.yaml"
    cfg.write_text("robot: r7\naccumulate_frames: 3\n")
    st = load(ServiceSettings, str(cfg), file_may_hold_others=True)
    assert st.robot == "r7"
    with pytest.raises(SettingsError, match="unknown setting 'accumulate_frames'"):
        load(ServiceSettings, str(cfg))


def test_a_typo_in_a_file_named_by_cabbage_config_is_refused_too(tmp_path, monkeypatch):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("robto: r2\n")
    monkeypatch.setenv("CABBAGE_CONFIG", str(cfg))
    with pytest.raises(SettingsError, match="unknown setting 'robto' in .*s.yaml .did you mean robot"):
        load(ServiceSettings)
    ServiceSettings()  # the class itself (the healthcheck's) does not judge another service's file


@pytest.mark.parametrize("level, want", [("debug", "DEBUG"), ("Warn", "WARNING"), ("ERROR", "ERROR")])
def test_log_levels_are_normalised(level, want):
    assert load(ServiceSettings, log_level=level).log_level == want


def test_a_bad_value_is_named_by_where_it_came_from_without_pydantic_urls(tmp_path, monkeypatch):
    monkeypatch.setenv("CABBAGE_LOG_LEVEL", "verbose")
    with pytest.raises(SettingsError) as err:
        load(ServiceSettings)
    assert str(err.value) == ("CABBAGE_LOG_LEVEL ('verbose'): 'verbose' is not a log level "
                              "(one of DEBUG, INFO, WARNING, ERROR, CRITICAL)")
    monkeypatch.delenv("CABBAGE_LOG_LEVEL")
    monkeypatch.setenv("CABBAGE_ACCUMULATE_FRAMES", "abc")
    with pytest.raises(SettingsError, match=r"^CABBAGE_ACCUMULATE_FRAMES \('abc'\): Input should be a valid integer"):
        load(_Fusionish)
    monkeypatch.delenv("CABBAGE_ACCUMULATE_FRAMES")
    cfg = tmp_path / "s.yaml"
    cfg.write_text("accumulate_frames: 0\nzenoh_connect: [tcp/a:1, 5]\n")
    with pytest.raises(SettingsError) as err:
        load(_Fusionish, str(cfg), status_period_s="x")
    text = str(err.value)
    assert f"{cfg}: accumulate_frames (0): Input should be greater than or equal to 1" in text
    assert f"{cfg}: zenoh_connect[1] (5): Input should be a valid string" in text
    assert "--set status_period_s ('x'): Input should be a valid number" in text
    assert "errors.pydantic.dev" not in text and "validation error" not in text


def test_a_service_refuses_bad_settings_with_exit_2(tmp_path):
    import subprocess
    import sys

    from shared.testing import REPO, peer_env

    cfg = tmp_path / "probe.yaml"
    cfg.write_text("stauts_period_s: 1\n")
    out = subprocess.run([sys.executable, "-m", "tests.shared.probe_service", "--config", str(cfg)], cwd=REPO,
                         env=peer_env(), capture_output=True, text=True, timeout=30, check=False)
    assert out.returncode == 2
    assert out.stderr.strip() == (f"probe: bad settings: unknown setting 'stauts_period_s' in {cfg} "
                                  "(did you mean status_period_s?)")


def test_help_lists_the_choices_of_a_fixed_set_and_says_what_is_required():
    from typing import Literal

    from shared.settings import describe

    class S(ServiceSettings):
        mode: Literal["nearest", "window"] = Field("nearest", description="how to match")
        stamp: Literal["start", "middle"] | None = Field(None, description="which instant")
        calib: str = Field(description="calibration file")

    lines = {ln.split()[0]: ln for ln in describe(S).splitlines()}
    assert lines["CABBAGE_MODE"].endswith("how to match (one of: nearest, window) [default: 'nearest']")
    assert "(one of: start, middle) [default: None]" in lines["CABBAGE_STAMP"]
    assert lines["CABBAGE_CALIB"].endswith("calibration file [required]")
    assert "one of" not in lines["CABBAGE_LOG_LEVEL"] and "Undefined" not in describe(S)


@pytest.mark.parametrize("env", [{"CABBAGE_ROBOT": "robot 1"}, {"CABBAGE_INSTANCE": "a/b"},
                                 {"CABBAGE_CAM": "cam/0"}, {"CABBAGE_LIDAR": "lidar*"}, {"CABBAGE_ROBOT": "r1\n"}])
def test_a_name_that_cannot_be_part_of_a_key_is_a_bad_setting_not_a_traceback(env):
    """It ended every service in keys.KeyError_ at its first key, after 'started' was logged."""
    import subprocess
    import sys

    from shared.testing import REPO, peer_env

    (name, value), = env.items()
    out = subprocess.run([sys.executable, "-m", "services.sync"], cwd=REPO, env=peer_env(**env),
                         capture_output=True, text=True, timeout=30, check=False)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert f"sync: bad settings: {name} ({value!r}): {value!r} cannot be part of a key: letters, digits, '_', " \
           "'-' and '.' only" in out.stderr, out.stderr


def test_instance_auto_names_the_process_in_every_service(monkeypatch):
    """It did in the detector only; a sync or fusion given CABBAGE_INSTANCE=auto answered as 'auto'."""
    from services.fusion.service import FusionSettings
    from services.sync.service import SyncSettings

    monkeypatch.setenv("CABBAGE_INSTANCE", "auto")
    assert load(SyncSettings).instance == keys.auto_instance()
    assert load(FusionSettings, camera_info="c.yaml", extrinsic="e.yaml").instance == keys.auto_instance()


def test_a_list_setting_that_is_not_json_is_a_named_settings_error(monkeypatch):
    """pydantic-settings' own error for it escaped load(): a traceback and exit 1, not one line."""
    from pydantic import Field

    from shared.settings import ServiceSettings, SettingsError, load

    class WithList(ServiceSettings):
        ports: list[int] = Field(default_factory=list)

    monkeypatch.setenv("CABBAGE_PORTS", "1,2")
    with pytest.raises(SettingsError, match="CABBAGE_PORTS|ports") as err:
        load(WithList)
    assert "takes JSON" in str(err.value)
    monkeypatch.setenv("CABBAGE_PORTS", "[1, 2]")
    assert load(WithList).ports == [1, 2]
