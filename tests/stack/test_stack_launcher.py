import io
import os
import signal
import sys
import textwrap
import time

import pytest

from services.stack.graph import GraphError, compose_hosts, compose_ports, interpolate, load_graph, localise
from services.stack.launcher import Launcher
from shared import keys
from shared.bus import ZenohBus
from shared.service import wait_for
from shared.testing import client_settings, free_port

COMPOSE = textwrap.dedent("""
    services:
      hub:
        image: cabbage
        command: ["python", "-m", "tests.shared.probe_service"]
        environment:
          CABBAGE_ROBOT: stackbot
          CABBAGE_INSTANCE: hub
          CABBAGE_ZENOH_MODE: router
          CABBAGE_ZENOH_LISTEN: tcp/0.0.0.0:7447
        env_file: [probe.env]
      leaf:
        image: cabbage
        command: ["python", "-m", "tests.shared.probe_service"]
        depends_on: [hub]
        environment:
          - CABBAGE_ROBOT=stackbot
          - CABBAGE_INSTANCE=leaf
          - CABBAGE_ZENOH_MODE=client
          - CABBAGE_ZENOH_CONNECT=tcp/hub:7447
          - CABBAGE_STATUS_PERIOD_S=${PROBE_PERIOD:-0.5}
      simonly:
        image: cabbage
        profiles: [sim]
        command: ["nice", "-n", "10", "python", "-m", "tests.shared.probe_service"]
        depends_on: [leaf]
        environment:
          CABBAGE_ROBOT: stackbot
          CABBAGE_INSTANCE: sim
          CABBAGE_ZENOH_CONNECT: tcp/hub:7447
""")


@pytest.fixture
def compose(tmp_path):
    (tmp_path / "probe.env").write_text("# robot-wide settings\nCABBAGE_LOG_LEVEL=INFO\n")
    path = tmp_path / "docker-compose.yml"
    path.write_text(COMPOSE)
    return path


def test_graph_follows_compose_semantics(compose):
    nodes = load_graph(compose, env={})
    assert [n.name for n in nodes] == ["hub", "leaf"]  # profile service left out, dependency order
    assert [n.name for n in load_graph(compose, ["sim"], env={})] == ["hub", "leaf", "simonly"]
    hub, leaf = nodes
    assert hub.env["CABBAGE_LOG_LEVEL"] == "INFO"  # from the env file
    assert leaf.env["CABBAGE_STATUS_PERIOD_S"] == "0.5"  # ${VAR:-default}
    assert load_graph(compose, env={"PROBE_PERIOD": "2"})[1].env["CABBAGE_STATUS_PERIOD_S"] == "2"
    local = localise(nodes, compose_hosts(compose), {7447: 17447})
    assert local[0].env["CABBAGE_ZENOH_LISTEN"] == "tcp/127.0.0.1:17447"
    assert local[1].env["CABBAGE_ZENOH_CONNECT"] == "tcp/127.0.0.1:17447"
    assert local[0].command[0] == sys.executable
    assert compose_ports(nodes) == {7447}
    simonly = localise(load_graph(compose, ["sim"], env={}), compose_hosts(compose))[2]
    assert simonly.command[:4] == ["nice", "-n", "10", sys.executable]  # the prefix stays, python is ours


def test_graph_errors_name_the_file(tmp_path):
    bad = tmp_path / "c.yml"
    bad.write_text("services:\n  a: {image: x}\n")
    with pytest.raises(GraphError, match="c.yml: service 'a' has no command"):
        load_graph(bad)
    bad.write_text("services:\n  a: {command: [x], depends_on: [b]}\n  b: {command: [y], depends_on: [a]}\n")
    with pytest.raises(GraphError, match="dependency cycle"):
        load_graph(bad)
    assert interpolate("${A:-x}/${B}", {"B": "y"}) == "x/y"


def test_launcher_runs_restarts_and_stops_the_graph(compose):
    port = free_port()
    nodes = localise(load_graph(compose, env={}), compose_hosts(compose), {7447: port})
    out = io.StringIO()
    launcher = Launcher(nodes, out=out, restart=True)
    launcher.start()
    try:
        with ZenohBus.open(client_settings(port)) as bus:
            assert wait_for(lambda: len(bus.alive(keys.all_alive("stackbot"), 0.5)) == 2, 20), out.getvalue()
            os.kill(launcher.pid("leaf"), signal.SIGKILL)
            assert wait_for(lambda: launcher.procs["leaf"].starts == 2, 10), out.getvalue()
            assert wait_for(lambda: len(bus.alive(keys.all_alive("stackbot"), 0.5)) == 2, 20), out.getvalue()
            assert launcher.procs["hub"].starts == 1  # nothing else restarted
    finally:
        codes = launcher.stop()
    assert codes == {"leaf": 0, "hub": 0}, out.getvalue()
    text = out.getvalue()
    assert "hub  | " in text and "leaf | " in text
    assert "leaf | exited with code -9" in text


def test_local_graph_keeps_the_farms_tls_door_open_and_narrows_plain_tcp(monkeypatch, tmp_path):
    """`cabbage up` with the router's certificates: the farm must reach tls/<robot>:7448 from outside."""
    import argparse

    from services.stack.cli import DEFAULT_COMPOSE
    from services.stack.graph import Node
    from services.stack.run import local_graph

    monkeypatch.setenv("CABBAGE_TLS_DIR", str(tmp_path))  # certificates present: the TLS door opens
    monkeypatch.delenv("CABBAGE_ROUTER_LISTEN", raising=False)
    nodes, _ = local_graph(argparse.Namespace(compose=DEFAULT_COMPOSE, only="router", env=[]), [])
    assert nodes[0].env["CABBAGE_ZENOH_LISTEN"] == "tcp/127.0.0.1:7447,tls/0.0.0.0:7448"
    # the door keeps its address when its port moves; a tls endpoint naming a compose service is local
    moved = localise([Node("r", ["python", "--connect=tls/router:7448"], {"L": "tls/0.0.0.0:7448,tcp/0.0.0.0:7447"})],
                     {"router"}, {7448: 17448, 7447: 17447})[0]
    assert moved.env["L"] == "tls/0.0.0.0:17448,tcp/127.0.0.1:17447"
    assert moved.command[1] == "--connect=tls/127.0.0.1:17448"
