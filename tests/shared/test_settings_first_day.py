"""Settings mistakes a newcomer makes on the first day, refused in their own terms."""

import pytest
from pydantic import Field

from shared.settings import ServiceSettings, SettingsError, describe, load


@pytest.mark.parametrize("var, value, bad", [
    ("CABBAGE_ZENOH_CONNECT", "127.0.0.1:7447", "'127.0.0.1:7447'"),  # the protocol left out
    ("CABBAGE_ZENOH_LISTEN", "tcp/127.0.0.1:0,7447", "'7447'"),
    ("CABBAGE_ZENOH_CONNECT", "tcp/", "'tcp/'"),
    ("CABBAGE_ZENOH_CONNECT", "tcp/127.0.0.1:74470", "'tcp/127.0.0.1:74470'"),  # a digit too many: links to nothing
])
def test_an_endpoint_without_its_protocol_is_named_with_its_variable(monkeypatch, var, value, bad):
    monkeypatch.setenv(var, value)
    with pytest.raises(SettingsError) as err:
        load(ServiceSettings)
    msg = str(err.value)
    assert msg.startswith(f"{var} ({value!r}): {bad}: not a Zenoh endpoint"), msg
    assert "tcp/127.0.0.1:7447" in msg  # the form to use


def test_endpoints_of_every_protocol_pass(monkeypatch):
    eps = "tcp/router:7447,tls/robot1.local:7448,udp/[::1]:7447,unixsock-stream/tmp/z.sock,quic/10.0.0.2:7447?x=1"
    monkeypatch.setenv("CABBAGE_ZENOH_CONNECT", eps)
    assert load(ServiceSettings).zenoh_connect == eps.split(",")


def test_an_env_file_line_pasted_into_a_settings_file_is_told_the_field_name(tmp_path):
    cfg = tmp_path / "sync.yaml"
    cfg.write_text("CABBAGE_ROBOT: r2\n")
    with pytest.raises(SettingsError, match=r"unknown setting 'CABBAGE_ROBOT' in .*sync.yaml "
                                            r"\(a settings file takes the field name: robot\)"):
        load(ServiceSettings, str(cfg))


def test_help_says_the_limits_a_value_must_keep():
    class _Cam(ServiceSettings):
        jpeg_quality: int = Field(90, ge=1, le=100, description="JPEG quality")
        fps: float | None = Field(None, gt=0, description="pace")

    lines = {ln.split()[0]: ln for ln in describe(_Cam).splitlines()}
    assert lines["CABBAGE_JPEG_QUALITY"].endswith("JPEG quality [default: 90; >= 1, <= 100]")
    assert lines["CABBAGE_FPS"].endswith("pace [default: None; > 0]")
    assert lines["CABBAGE_ROBOT"].endswith("[default: 'robot1']")  # no limits, nothing added
