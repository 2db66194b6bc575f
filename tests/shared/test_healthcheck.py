"""The compose healthcheck: cheap to start, right about a real service, clear about a bad reply."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import zenoh

from shared import keys
from shared.codec import encode, encoding_of
from shared.endpoints import ENDPOINT_FORM
from shared.healthcheck import _FIELDS, STATUS_ENCODING, ReplyError, _from_environment, parse_status, verdict
from shared.schemas import Status
from shared.settings import ServiceSettings
from shared.testing import REPO, free_port, peer_env
from tests.shared.badinput import running

STATUS = Status(service="sync", instance="0", robot="rh", pid=7, uptime_s=3.5, counters={"frames": 2})


def _healthcheck(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "shared.healthcheck", *args], check=False, cwd=REPO,
                          capture_output=True, text=True, timeout=60, env=peer_env(**env))


STATUSES = [
    STATUS,
    Status(service="fusion", instance="sim", robot="r", pid=2**31, uptime_s=0, counters={}, info={}),
    Status(service="lidar", instance="0", robot="r", pid=1, uptime_s=1e9, counters={"thread_errors": 2, "big": 2**62},
           rates={"x": 1.5}, latency_ms={"a": {"p50": 1.0}},
           info={"failed_workers": {"rx": "OSError: gone"}, "cam": "cam0", "shard": {"members": [1, 2]}}),
]


@pytest.mark.parametrize("st", STATUSES)
def test_the_check_reads_every_status_the_codec_writes_as_the_model_reads_it(st):
    assert STATUS_ENCODING == encoding_of(Status)
    assert set(_FIELDS) <= set(Status.model_fields)
    assert verdict("k", parse_status(encode(st), encoding_of(Status))) == verdict("k", st)


def test_a_check_imports_neither_pydantic_nor_numpy():
    """A check is a new process every 10 s in every container: 0.4 s of CPU with the bus's imports.
    The whole run of one, not only its import: the check imports Zenoh and msgpack where it needs them."""
    probe = ("import runpy, sys\n"
             "sys.argv = ['healthcheck', 'lidar', '--timeout', '0.2', '--connect', 'tcp/127.0.0.1:1']\n"
             "try:\n    runpy.run_module('shared.healthcheck', run_name='__main__')\nexcept SystemExit as e:\n"
             "    assert e.code == 1, e.code\n"
             "print(sorted(m for m in ('numpy', 'pydantic', 'pydantic_settings', 'yaml', 'shared.bus', 'shared.schemas', "
             "'shared.settings') if m in sys.modules), 'zenoh' in sys.modules)")
    env = {k: v for k, v in peer_env().items() if k != "CABBAGE_CONFIG"}
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip().splitlines()[-1] == "[] True", out.stdout + out.stderr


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
    with pytest.raises(ReplyError, match="info.failed_workers is"):
        parse_status(msgpack.packb({**doc, "info": {"failed_workers": ["rx"]}}), STATUS_ENCODING)
    with pytest.raises(ReplyError, match="counters.thread_errors is"):
        parse_status(msgpack.packb({**doc, "counters": {"thread_errors": "1"}}), STATUS_ENCODING)
    with pytest.raises(ReplyError, match="not msgpack"):  # a map key msgpack can hold and a dict cannot
        parse_status(b"\x81\x91\x01\x02", STATUS_ENCODING)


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


def test_a_service_configured_by_a_zenoh_file_is_checked_through_that_files_endpoints(tmp_path):
    """A service whose session comes from CABBAGE_ZENOH_CONFIG (no CABBAGE_ZENOH_CONNECT): the check
    reads the same file, in client mode; it said "no endpoint" and exited 2, so the container never
    became healthy. A file Zenoh cannot read is named."""
    from services.sync.service import SyncSettings, main

    with running("sync", SyncSettings(robot="rh"), main) as h:
        port = int(h.svc.settings.zenoh_listen[0].rsplit(":", 1)[1])
        conf = tmp_path / "client.json5"
        ep = json.dumps([f"tcp/127.0.0.1:{port}"])  # connect to the service, and listen on its own port too
        conf.write_text(f"{{ mode: 'peer', connect: {{ endpoints: {ep} }}, listen: {{ endpoints: {ep} }} }}")
        ok = _healthcheck("sync", CABBAGE_ROBOT="rh", CABBAGE_ZENOH_CONFIG=str(conf), CABBAGE_ZENOH_CONNECT="")
        wins = _healthcheck("sync", "--timeout", "0.5", "--connect", "tcp/127.0.0.1:1", CABBAGE_ROBOT="rh",
                            CABBAGE_ZENOH_CONFIG=str(conf))
    assert ok.returncode == 0 and ok.stdout.startswith("healthy: cabbage/rh/sync/0/status: up "), ok.stdout + ok.stderr
    assert wins.returncode == 1 and "tcp/127.0.0.1:1" in wins.stdout, wins.stdout + wins.stderr  # --connect wins
    (tmp_path / "bad.json5").write_text("{ mode: ")
    bad = _healthcheck("sync", CABBAGE_ZENOH_CONFIG=str(tmp_path / "bad.json5"))
    assert bad.returncode == 2 and f"CABBAGE_ZENOH_CONFIG {tmp_path / 'bad.json5'}: not a usable Zenoh config" in \
        bad.stderr and "Traceback" not in bad.stderr, bad.stderr


@pytest.mark.parametrize("named", ["this host", "another host"])
def test_instance_auto_finds_the_replica_named_after_this_host(named):
    """docker compose up --scale detector=3: the replicas share one environment, CABBAGE_INSTANCE=auto,
    and each names itself <hostname>-<pid>. The check asked for an instance called "auto" and found
    none, so every replica was unhealthy; it now takes the one named after its container's hostname."""
    from services.sync.service import SyncSettings, main

    name = keys.auto_instance() if named == "this host" else "elsewhere-" + keys.auto_instance().rsplit("-", 1)[1]
    with running("sync", SyncSettings(robot="rh", instance=name), main) as h:
        port = int(h.svc.settings.zenoh_listen[0].rsplit(":", 1)[1])
        out = _healthcheck("sync", "--timeout", "1", "--connect", f"tcp/127.0.0.1:{port}", CABBAGE_ROBOT="rh",
                           CABBAGE_INSTANCE="auto")
    if named == "this host":
        assert out.returncode == 0, out.stdout + out.stderr
        assert out.stdout.startswith(f"healthy: cabbage/rh/sync/{name}/status: up "), out.stdout
    else:
        assert out.returncode == 1, out.stdout + out.stderr
        assert (f"cabbage/rh/sync/*/status: no status answer from the instance named {keys.host_prefix()}<pid> "
                "within 1.0 s") in out.stdout, out.stdout


def test_instance_auto_with_two_replicas_named_after_this_host_is_unhealthy_and_says_why():
    """Containers sharing a hostname (network_mode: host): a review's repro had every check of the
    replica whose worker died answer healthy with the other replica's status."""
    from services.sync.service import SyncSettings, main
    from shared.bus import ZenohBus
    from shared.testing import peer_settings

    names = [keys.host_prefix() + "7", keys.host_prefix() + "8"]
    with running("sync", SyncSettings(robot="rh", instance=names[0]), main) as h:
        port = int(h.svc.settings.zenoh_listen[0].rsplit(":", 1)[1])
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as other:
            other.queryable(keys.status("rh", "sync", names[1]), lambda: Status(
                service="sync", instance=names[1], robot="rh", pid=8, uptime_s=1.0, counters={"thread_errors": 1}))
            out = _healthcheck("sync", "--timeout", "1", "--connect", f"tcp/127.0.0.1:{port}", CABBAGE_ROBOT="rh",
                               CABBAGE_INSTANCE="auto")
    assert out.returncode == 1, out.stdout + out.stderr
    assert (f"2 instances are named after this host ({names[0]}, {names[1]}): which one is this container's "
            "cannot be told; give each container its own hostname") in out.stdout, out.stdout


def test_auto_names_are_told_apart_from_other_names():
    assert keys.is_auto_of_this_host(keys.auto_instance()) and keys.is_auto_of_this_host(keys.auto_instance(7))
    assert not keys.is_auto_of_this_host(keys.host_prefix() + "gpu")
    assert not keys.is_auto_of_this_host("0") and not keys.is_auto_of_this_host(keys.host_prefix())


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
    assert _from_environment() == (ServiceSettings().robot, ServiceSettings().instance, ["tcp/a:1", "tcp/b:2"], None)
    monkeypatch.setenv("CABBAGE_ROBOT", "r7")
    monkeypatch.setenv("CABBAGE_INSTANCE", "left")
    assert _from_environment() == ("r7", "left", ["tcp/a:1", "tcp/b:2"], None)
    conf = tmp_path / "svc.yaml"
    conf.write_text("instance: right\nzenoh_connect: [tcp/c:3]\n")
    monkeypatch.setenv("CABBAGE_CONFIG", str(conf))
    monkeypatch.delenv("CABBAGE_ZENOH_CONNECT")
    assert _from_environment() == ("r7", "left", ["tcp/c:3"], None)  # the environment over the file, as for the service
    monkeypatch.delenv("CABBAGE_INSTANCE")
    assert _from_environment() == ("r7", "right", ["tcp/c:3"], None)


@pytest.mark.parametrize(("args", "env", "origin"), [
    (["--connect", "127.0.0.1:7447"], {}, "--connect '127.0.0.1:7447'"),
    ([], {"CABBAGE_ZENOH_CONNECT": "tcp/127.0.0.1:7447,nope"}, "CABBAGE_ZENOH_CONNECT 'nope'"),
])
def test_an_endpoint_without_its_protocol_is_named_not_a_traceback(args, env, origin):
    out = _healthcheck("lidar", *args, **env)
    assert out.returncode == 2 and out.stderr.strip() == (
        f"healthcheck: {origin}: not a Zenoh endpoint ({ENDPOINT_FORM}: e.g. tcp/127.0.0.1:7447)"), out.stderr


@pytest.mark.parametrize(("args", "env", "stderr"), [
    (["--timeout", "nan"], {}, "argument --timeout: 'nan': give seconds above 0 and below 3600"),
    (["--timeout", "-1"], {}, "argument --timeout: '-1': give seconds above 0 and below 3600"),
    (["--connect", "tcp/127.0.0.1:1"], {"CABBAGE_ROBOT": "robot 1"}, "robot='robot 1': key segments may hold only"),
    (["--connect", "tcp/127.0.0.1:1", "--instance", "a/b"], {}, "instance='a/b': key segments may hold only"),
])
def test_a_setting_or_argument_that_cannot_work_exits_2_and_says_which(args, env, stderr):
    out = _healthcheck("lidar", *args, **env)
    assert out.returncode == 2 and stderr in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_with_a_settings_file_a_given_endpoint_wins_and_a_bad_variable_is_named(monkeypatch, tmp_path):
    from shared.settings import SettingsError

    conf = tmp_path / "svc.yaml"
    conf.write_text("robot: ry\n")
    monkeypatch.setenv("CABBAGE_CONFIG", str(conf))
    monkeypatch.setenv("CABBAGE_ZENOH_CONNECT", "127.0.0.1:7447")
    assert _from_environment(["tcp/127.0.0.1:9"]) == ("ry", "0", ["tcp/127.0.0.1:9"], None)
    with pytest.raises(SettingsError, match="CABBAGE_ZENOH_CONNECT"):
        _from_environment()


def test_variables_are_read_in_any_case_as_the_services_read_them(monkeypatch):
    for name in ("CABBAGE_CONFIG", "CABBAGE_ROBOT", "CABBAGE_INSTANCE", "CABBAGE_ZENOH_CONNECT"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("cabbage_robot", "r2")
    monkeypatch.setenv("Cabbage_Zenoh_Connect", "tcp/a:1")
    assert _from_environment() == ("r2", "0", ["tcp/a:1"], None) == (
        ServiceSettings().robot, ServiceSettings().instance, ServiceSettings().zenoh_connect, None)
