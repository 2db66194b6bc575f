"""The farm's connection settings: a TLS endpoint needs the whole client identity, and says which part is missing."""

import json

import pytest

from services.farm.service import FarmConfigError, FarmOptions, zenoh_config
from tests.router.helpers import DEPLOY


@pytest.fixture
def identity(tmp_path):
    for name in ("ca.pem", "farm.pem", "farm.key"):
        (tmp_path / name).write_text("placeholder: only existence is checked before the session opens\n")
    return tmp_path


def test_connect_and_identity_become_an_mtls_client_config(identity):
    conf = zenoh_config(FarmOptions(connect=["tls/robot1.local:7448"], ca=str(identity / "ca.pem"),
                                    cert=str(identity / "farm.pem"), key=str(identity / "farm.key")))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/robot1.local:7448"]
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["connect_certificate"] == str(identity / "farm.pem")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_command_line_overrides_the_deployed_farm_file(identity):
    conf = zenoh_config(FarmOptions(config=str(DEPLOY / "zenoh" / "farm.json5"), connect=["tls/10.1.2.3:7448"],
                                    ca=str(identity / "ca.pem"), cert=str(identity / "farm.pem"),
                                    key=str(identity / "farm.key")))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/10.1.2.3:7448"]
    assert json.loads(conf.get_json("transport/link/tls/verify_name_on_connect")) is True


@pytest.mark.parametrize("opts, reason", [
    ({"connect": ["tls/h:7448"]}, "needs the farm's --ca"),
    ({"connect": ["tls/h:7448"], "ca": "ID/ca.pem"}, "needs the farm's --cert"),
    ({"connect": ["tls/h:7448"], "ca": "ID/ca.pem", "cert": "ID/farm.pem"}, "needs the farm's --key"),
    ({"connect": ["tls/h:7448"], "ca": "ID/nope.pem"}, "--ca ID/nope.pem: no such file"),
    ({"connect": ["robot1:7448"]}, "--connect robot1:7448: not a Zenoh endpoint"),
    ({}, "no endpoint to connect to"),
    ({"config": "ID/missing.json5"}, "--config ID/missing.json5: no such file"),
])
def test_bad_settings_are_named(identity, opts, reason):
    def at(v):
        return [at(x) for x in v] if isinstance(v, list) else v.replace("ID", str(identity))

    opts = {k: at(v) for k, v in opts.items()}
    with pytest.raises(FarmConfigError) as err:
        zenoh_config(FarmOptions(**opts))
    assert reason.replace("ID", str(identity)) in str(err.value)


def test_one_session_per_robot_router(identity):
    """A Zenoh client keeps one router: two --connect endpoints make two configs, same identity."""
    from services.farm.service import zenoh_configs

    confs = zenoh_configs(FarmOptions(connect=["tls/robot1:7448", "tls/robot2:7448"], ca=str(identity / "ca.pem"),
                                      cert=str(identity / "farm.pem"), key=str(identity / "farm.key")))
    assert [json.loads(c.get_json("connect/endpoints")) for c in confs] == [["tls/robot1:7448"], ["tls/robot2:7448"]]
    assert all(json.loads(c.get_json("transport/link/tls/enable_mtls")) is True for c in confs)


def test_a_config_file_with_several_routers_gets_one_session_each(identity, tmp_path):
    """The file's endpoints, without --connect: one client keeps one router, so one session each."""
    from services.farm.service import zenoh_configs

    f = tmp_path / "farm.json5"
    f.write_text(json.dumps({"mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]},
                             "scouting": {"multicast": {"enabled": False}}}))
    confs = zenoh_configs(FarmOptions(config=str(f)))
    assert [json.loads(c.get_json("connect/endpoints")) for c in confs] == [["tcp/127.0.0.1:7001"],
                                                                             ["tcp/127.0.0.1:7002"]]
