import io
import os
import signal
import sys
import textwrap
from pathlib import Path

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


def test_the_project_env_file_gives_defaults_that_the_environment_overrides(compose):
    """Compose interpolates from ``.env`` beside the file, the shell winning: so does the graph."""
    (compose.parent / ".env").write_text("# project\nCOMPOSE_PROJECT_NAME=probe\nPROBE_PERIOD='3'\n")
    assert load_graph(compose, env={})[1].env["CABBAGE_STATUS_PERIOD_S"] == "3"
    assert load_graph(compose, env={"PROBE_PERIOD": "4"})[1].env["CABBAGE_STATUS_PERIOD_S"] == "4"
    (compose.parent / ".env").write_text("PROBE_PERIOD\n")
    with pytest.raises(GraphError, match=r"\.env: line 'PROBE_PERIOD' is not KEY=VALUE"):
        load_graph(compose, env={})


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


def _py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def test_launcher_reports_which_services_ended_in_failure():
    from services.stack.graph import Node

    nodes = [
        Node("crashloop", _py("import sys; sys.exit(3)"), {}),
        Node("fine", _py("import time; time.sleep(60)"), {}),
        Node("badstop", _py("import signal, sys, time\n"
                            "signal.signal(signal.SIGTERM, lambda *_: sys.exit(5))\nprint('up', flush=True)\n"
                            "time.sleep(60)"), {}),
    ]
    out = io.StringIO()
    launcher = Launcher(nodes, out=out, restart=True, max_restarts=2)
    launcher.start()
    try:
        assert wait_for(lambda: "crashloop" in launcher.failures(), 15), out.getvalue()
        assert launcher.procs["crashloop"].starts == 3  # the first run and 2 restarts
        assert wait_for(lambda: "badstop   | up" in out.getvalue(), 10), out.getvalue()
    finally:
        launcher.stop()
    assert launcher.failures() == {"crashloop": "gave up after 2 restarts (last exit code 3)",
                                   "badstop": "exited with code 5 at stop"}
    assert "crashloop | gave up after 2 restarts (last exit code 3)" in out.getvalue()


def test_a_service_that_does_not_stop_leaves_its_stacks_in_the_log_and_is_killed():
    """It ignores SIGTERM (as one hung in its stop would): after the grace it gets SIGUSR1, which
    the service runner turns into every thread's stack on stderr, and then SIGKILL."""
    from services.stack.graph import Node

    code = ("import faulthandler, signal, time\n"
            "faulthandler.register(signal.SIGUSR1, all_threads=True)\n"
            "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "def stuck_in_its_stop():\n"
            "    time.sleep(60)\n"
            "print('up', flush=True)\n"
            "stuck_in_its_stop()\n")
    out = io.StringIO()
    launcher = Launcher([Node("stuck", _py(code), {})], out=out, restart=False)
    launcher.start()
    try:
        assert wait_for(lambda: "stuck | up" in out.getvalue(), 10), out.getvalue()
    finally:
        codes = launcher.stop(grace=0.5)
    assert codes == {"stuck": -signal.SIGKILL}
    assert launcher.failures() == {"stuck": "did not stop within 0.5 s: killed"}
    assert wait_for(lambda: "in stuck_in_its_stop" in out.getvalue(), 5), out.getvalue()


def test_without_restart_a_non_zero_exit_is_a_failure_and_a_zero_exit_is_not():
    from services.stack.graph import Node

    nodes = [Node("done", _py("pass"), {}), Node("broken", _py("import sys; sys.exit(4)"), {})]
    launcher = Launcher(nodes, out=io.StringIO(), restart=False)
    launcher.start()
    try:
        assert wait_for(lambda: all(p.exits for p in launcher.procs.values()), 10)
    finally:
        launcher.stop()
    assert launcher.failures() == {"broken": "exited with code 4 (not restarted)"}
    assert all(p.starts == 1 for p in launcher.procs.values())


def test_cabbage_up_exits_non_zero_and_names_the_failed_service(tmp_path):
    import subprocess

    from shared.testing import REPO

    compose = tmp_path / "docker-compose.yml"
    compose.write_text(textwrap.dedent("""
        services:
          ok:
            command: ["python", "-c", "import time; time.sleep(60)"]
          broken:
            command: ["python", "-c", "import sys; sys.exit(7)"]
    """))
    out = subprocess.run([sys.executable, "-m", "shared.cli", "up", "--compose", str(compose), "--duration", "1.5",
                          "--no-restart"], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                         capture_output=True, text=True, timeout=60, check=False)
    text = out.stdout + out.stderr
    assert out.returncode == 1, text
    assert "broken exited with code 7 (not restarted)" in text and "1 of 2 services ended in failure: broken" in text
    compose.write_text(textwrap.dedent("""
        services:
          ok:
            command: ["python", "-c", "import time; time.sleep(60)"]
    """))
    out = subprocess.run([sys.executable, "-m", "shared.cli", "up", "--compose", str(compose), "--duration", "1"],
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 0, out.stdout + out.stderr  # stopped by SIGTERM without a handler: a clean stop


def test_log_dir_keeps_every_run_and_closes_each_runs_file(tmp_path):
    """--logs: each run of a service appends to DIR/<service>.log, and no descriptor on it is left
    open once the runs have ended (a crash-looping service must not pile up files in `cabbage up`)."""
    from services.stack.graph import Node

    nodes = [Node("flaky", _py("import sys; print('run', flush=True); sys.exit(3)"), {})]
    launcher = Launcher(nodes, out=io.StringIO(), restart=True, max_restarts=2, log_dir=tmp_path / "logs")
    launcher.start()
    try:
        assert wait_for(lambda: "flaky" in launcher.failures(), 15)
    finally:
        launcher.stop()
    log_file = tmp_path / "logs" / "flaky.log"
    assert wait_for(lambda: log_file.read_text().count("run\n") == 3, 5), log_file.read_text()

    def open_on_it() -> int:
        n = 0
        for fd in os.listdir("/proc/self/fd"):
            try:
                n += os.readlink(f"/proc/self/fd/{fd}") == str(log_file)
            except OSError:
                pass
        return n

    assert wait_for(lambda: open_on_it() == 0, 5), f"{open_on_it()} descriptors still open on {log_file}"


def test_free_ports_also_move_the_virtual_mid40s_udp_port(monkeypatch):
    """Two sim stacks on one host (`--free-ports`, the e2e tests beside a demo) must not share the
    virtual sensor: its command port is not a Zenoh endpoint, so it is moved on its own."""
    import argparse

    from services.stack.cli import DEFAULT_COMPOSE
    from services.stack.run import local_graph

    monkeypatch.delenv("CABBAGE_MID40_PORT", raising=False)

    def mid40_ports(free: bool) -> tuple[str, str]:
        args = argparse.Namespace(compose=DEFAULT_COMPOSE, only="mid40-sim,lidar-sim", env=[], free_ports=free)
        nodes = {n.name: n for n in local_graph(args, ["sim"])[0]}
        cmd = nodes["mid40-sim"].command
        return cmd[cmd.index("--cmd-port") + 1], nodes["lidar-sim"].env["CABBAGE_DEVICE_CMD_PORT"]

    assert mid40_ports(False) == ("65000", "65000")
    a, b = mid40_ports(True), mid40_ports(True)
    assert a[0] == a[1] and b[0] == b[1]  # the sensor and its client agree
    assert "65000" not in (a[0], b[0]) and a[0] != b[0], (a, b)


def test_services_stop_when_the_launcher_is_killed(tmp_path):
    """`cabbage up` killed -9 (or by the OOM killer): its services, each in its own session, get
    SIGTERM from the kernel and stop, rather than live on holding the ports and the sensor."""
    import subprocess

    pidfile = tmp_path / "pid"
    child = ("import os, signal, sys, time\n"
             f"open({str(pidfile)!r}, 'w').write(str(os.getpid()))\n"
             "signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))\n"
             "time.sleep(120)")
    launcher_code = ("import io, sys, time\n"
                     "from services.stack.graph import Node\n"
                     "from services.stack.launcher import Launcher\n"
                     f"Launcher([Node('svc', [sys.executable, '-c', {child!r}], {{}})], out=io.StringIO()).start()\n"
                     "time.sleep(120)")
    from services.stack.launcher import REPO

    up = subprocess.Popen([sys.executable, "-c", launcher_code], cwd=REPO)
    try:
        assert wait_for(lambda: pidfile.exists() and pidfile.read_text().strip(), 20), "the service never started"
        svc = int(pidfile.read_text())
        up.kill()
        up.wait(10)

        def gone() -> bool:
            try:
                os.kill(svc, 0)
            except ProcessLookupError:
                return True
            # a zombie of init's is gone too
            return Path(f"/proc/{svc}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"

        assert wait_for(gone, 5), f"service {svc} outlived its launcher"
    finally:
        up.kill()
