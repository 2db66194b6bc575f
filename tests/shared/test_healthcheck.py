"""The compose healthcheck: cheap to start, right about a real service, clear about a bad reply."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import zenoh

from shared import keys
from shared.codec import encode, encoding_of
from shared.healthcheck import _FIELDS, STATUS_ENCODING, ReplyError, _from_environment, parse_status, verdict
from shared.schemas import Status
from shared.settings import ServiceSettings
from shared.testing import REPO, free_port, peer_env
from tests.shared.badinput import running

STATUS = Status(service="sync", instance="0", robot="rh", pid=7, uptime_s=3.5, counters={"frames": 2})


def _healthcheck(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "shared.healthcheck", *args], check=False, cwd=REPO,
                          capture_output=True, text=True, timeout=60, env=peer_env(**env))


def test_the_check_reads_the_status_schema_it_is_held_to():
    assert STATUS_ENCODING == encoding_of(Status)
    assert set(_FIELDS) <= set(Status.model_fields)
    assert parse_status(encode(STATUS), encoding_of(Status))["counters"] == {"frames": 2}


def test_a_check_imports_neither_pydantic_nor_numpy():
    """A check is a new process every 30 s in every container: 0.4 s of CPU with the bus's imports."""
    probe = ("import sys, shared.healthcheck; print(sorted(m for m in ('numpy', 'pydantic', 'pydantic_settings', "
             "'shared.bus', 'shared.schemas', 'shared.settings') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


@pytest.mark.parametrize(("payload", "encoding", "reason"), [
    (encode(STATUS), "application/msgpack;cabbage.Objects.v1", "encoding 'application/msgpack;cabbage.Objects.v1'"),
    (b"\xc1\x00", STATUS_ENCODING, "not msgpack"),
    (json.dumps([1, 2]).encode(), STATUS_ENCODING, "not msgpack"),
    (encode(STATUS)[:-3], STATUS_ENCODING, "not msgpack"),
])
def test_a_reply_that_is_no_status_says_what_it_is(payload, encoding, reason):
    with pytest.raises(ReplyError, match=reason):
        parse_status(payload, encoding)


def test_a_status_missing_a_field_or_of_the_wrong_type_names_the_field():
    import msgpack

    doc = msgpack.unpackb(encode(STATUS))
    for name, bad in (("pid", "seven"), ("uptime_s", None), ("counters", [1]), ("service", 3), ("pid", True)):
        with pytest.raises(ReplyError, match=f"field '{name}'"):
            parse_status(msgpack.packb({**doc, name: bad}), STATUS_ENCODING)
    with pytest.raises(ReplyError, match="a msgpack list, not a map"):
        parse_status(msgpack.packb([doc]), STATUS_ENCODING)


def test_verdict_reads_a_status_or_its_fields_alike():
    died = STATUS.model_copy(update={"counters": {"thread_errors": 1}, "info": {"failed_workers": {"w": "boom"}}})
    assert verdict("k", STATUS) == verdict("k", STATUS.model_dump()) == (True, "k: up 4 s, pid 7, thread_errors=0")
    assert verdict("k", died.model_dump()) == (False, "k: up 4 s, pid 7, thread_errors=1; worker w died: boom")


def test_a_running_service_is_healthy_and_another_instance_is_not():
    from services.sync.service import SyncSettings, main

    with running("sync", SyncSettings(robot="rh"), main) as h:
        port = int(h.svc.settings.zenoh_listen[0].rsplit(":", 1)[1])
        ok = _healthcheck("sync", "--connect", f"tcp/127.0.0.1:{port}", CABBAGE_ROBOT="rh")
        other = _healthcheck("sync", "--instance", "9", "--timeout", "0.5", "--connect", f"tcp/127.0.0.1:{port}",
                             CABBAGE_ROBOT="rh")
    assert ok.returncode == 0 and ok.stdout.startswith("healthy: cabbage/rh/sync/0/status: up "), ok.stdout + ok.stderr
    assert other.returncode == 1 and "cabbage/rh/sync/9/status: no status answer within 0.5 s" in other.stdout


def test_a_malformed_status_reply_is_unhealthy_and_says_why():
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        key = keys.status("rh", "lidar", "0")
        q = session.declare_queryable(key, lambda query: query.reply(key, b"\x92\x01\x02", encoding=STATUS_ENCODING))
        out = _healthcheck("lidar", "--timeout", "1", "--connect", f"tcp/127.0.0.1:{port}", CABBAGE_ROBOT="rh")
        q.undeclare()
    assert out.returncode == 1, out.stdout + out.stderr
    assert out.stdout.startswith("unhealthy: cabbage/rh/lidar/0/status: no valid status answer within 1.0 s "
                                 "(malformed: a msgpack list, not a map)"), out.stdout


def test_robot_instance_and_endpoints_come_from_the_environment_or_its_settings_file(monkeypatch, tmp_path):
    for name in ("CABBAGE_CONFIG", "CABBAGE_ROBOT", "CABBAGE_INSTANCE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("CABBAGE_ZENOH_CONNECT", "tcp/a:1, tcp/b:2")
    assert _from_environment() == (ServiceSettings().robot, ServiceSettings().instance, ["tcp/a:1", "tcp/b:2"])
    monkeypatch.setenv("CABBAGE_ROBOT", "r7")
    monkeypatch.setenv("CABBAGE_INSTANCE", "left")
    assert _from_environment() == ("r7", "left", ["tcp/a:1", "tcp/b:2"])
    conf = tmp_path / "svc.yaml"
    conf.write_text("instance: right\nzenoh_connect: [tcp/c:3]\n")
    monkeypatch.setenv("CABBAGE_CONFIG", str(conf))
    monkeypatch.delenv("CABBAGE_ZENOH_CONNECT")
    assert _from_environment() == ("r7", "left", ["tcp/c:3"])  # the environment over the file, as for the service
    monkeypatch.delenv("CABBAGE_INSTANCE")
    assert _from_environment() == ("r7", "right", ["tcp/c:3"])


@pytest.mark.parametrize(("args", "env", "origin"), [
    (["--connect", "127.0.0.1:7447"], {}, "--connect '127.0.0.1:7447'"),
    ([], {"CABBAGE_ZENOH_CONNECT": "tcp/127.0.0.1:7447,nope"}, "CABBAGE_ZENOH_CONNECT 'nope'"),
])
def test_an_endpoint_without_its_protocol_is_named_not_a_traceback(args, env, origin):
    out = _healthcheck("lidar", *args, **env)
    assert out.returncode == 2 and out.stderr.strip() == (
        f"healthcheck: {origin}: not a Zenoh endpoint (<protocol>/<address>, e.g. tcp/127.0.0.1:7447)"), out.stderr
