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
        restart: unless-stopped
        command: ["python", "-m", "tests.shared.probe_service"]
        environment:
          CABBAGE_ROBOT: stackbot
          CABBAGE_INSTANCE: hub
          CABBAGE_ZENOH_MODE: router
          CABBAGE_ZENOH_LISTEN: tcp/0.0.0.0:7447
        env_file: [probe.env]
      leaf:
        image: cabbage
        restart: unless-stopped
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


def test_a_string_command_is_split_into_shell_words_and_camera_sim_stamps_no_offset(tmp_path):
    compose = tmp_path / "docker-compose.yml"
    compose.write_text('services:\n  a:\n    command: python -c "print(1)"\n')
    assert load_graph(compose, env={})[0].command == ["python", "-c", "print(1)"]  # was ['-c', '"print(1)"']
    nodes = {n.name: n for n in load_graph(Path(__file__).resolve().parents[2] / "docker-compose.yml", ["sim"],
                                           env={})}
    # camera.env's offset is a device's; the simulator stamps its frames at mid-exposure
    assert nodes["camera-sim"].env["CABBAGE_STAMP_OFFSET_MS"] == "0"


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
    with pytest.raises(GraphError, match=r"\.env: line 1 'PROBE_PERIOD' is not KEY=VALUE"):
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


def _cabbage(*args, timeout=60, **kw):
    import subprocess

    from shared.testing import REPO

    return subprocess.run([sys.executable, "-m", "shared.cli", *args], cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=timeout, check=False, **kw)


_SLEEPER = 'ok: {command: ["python", "-c", "import time; time.sleep(60)"]}'
_BROKEN = 'broken: {restart: unless-stopped, command: ["python", "-c", "import sys; sys.exit(7)"]}'


def _compose_file(tmp_path: Path, *services: str) -> Path:
    """A compose file of the given one-line service entries."""
    compose = tmp_path / "docker-compose.yml"
    compose.write_text("services:\n" + "".join(f"  {s}\n" for s in services))
    return compose


def test_cabbage_up_exits_non_zero_and_names_the_failed_service(tmp_path):
    compose = _compose_file(tmp_path, _SLEEPER, _BROKEN)
    out = _cabbage("up", "--compose", str(compose), "--duration", "1.5", "--no-restart")
    text = out.stdout + out.stderr
    assert out.returncode == 1, text
    assert "broken exited with code 7 (not restarted)" in text and "1 of 2 services ended in failure: broken" in text
    _compose_file(tmp_path, _SLEEPER)
    out = _cabbage("up", "--compose", str(compose), "--duration", "1")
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


class _BrokenPipe(io.StringIO):
    """A terminal that went away (`cabbage up | head` after head exits)."""

    def write(self, s):
        raise BrokenPipeError(32, "Broken pipe")


def _chatty(done: Path, lines: int = 20_000) -> str:
    # 20,000 lines of 100 bytes: 2 MB, thirty times what a pipe holds
    return (f"import sys\nfor i in range({lines}):\n    print('x' * 99, flush=True)\n"
            f"open({str(done)!r}, 'w').write('done')\n")


def test_a_terminal_that_goes_away_does_not_freeze_the_services(tmp_path):
    """The reader of a service's output must keep reading whatever becomes of the terminal: a
    reader that stopped left the service blocked on its next write once the pipe filled."""
    from services.stack.graph import Node

    done = tmp_path / "done"
    launcher = Launcher([Node("chatty", _py(_chatty(done)), {})], out=_BrokenPipe(), restart=False,
                        log_dir=tmp_path / "logs")
    launcher.start()
    try:
        assert wait_for(done.exists, 30), "the service blocked on its output"
        assert wait_for(lambda: launcher.procs["chatty"].exits == [0], 10)
    finally:
        launcher.stop()
    # the log still has every line
    assert wait_for(lambda: (tmp_path / "logs" / "chatty.log").read_text().count("\n") == 20_000, 5)


def test_a_log_file_that_cannot_be_written_and_a_terminal_that_is_not_utf8(tmp_path, caplog):
    from services.stack.graph import Node

    done = tmp_path / "done"
    logs = tmp_path / "logs"
    (logs / "chatty.log").mkdir(parents=True)  # a folder where the log file should go
    raw = io.BytesIO()
    out = io.TextIOWrapper(raw, encoding="ascii", write_through=True)
    code = ("import sys\nsys.stdout.buffer.write(b'caf\\xc3\\xa9 \\xff\\n')\nsys.stdout.flush()\n"
            + _chatty(done, 2_000))
    launcher = Launcher([Node("chatty", _py(code), {})], out=out, restart=False, log_dir=logs)
    with caplog.at_level("WARNING", logger="cabbage.up"):
        launcher.start()
        try:
            assert wait_for(done.exists, 30), "the service blocked on its output"
            assert wait_for(lambda: launcher.procs["chatty"].exits == [0], 10)
        finally:
            launcher.stop()
    text = raw.getvalue().decode("ascii")
    assert "chatty | caf\\xe9 \\ufffd" in text and text.count("x" * 99) == 2_000
    assert [r.getMessage() for r in caplog.records if "cannot write" in r.getMessage()] == [
        f"cannot write {logs / 'chatty.log'} (Is a directory): chatty's output goes to the terminal only"]


def test_one_services_back_off_does_not_hold_back_anothers_restart(tmp_path):
    """Back-offs ran inside the watcher's loop: a service waiting 10 s for its restart held up
    the report and restart of every other one for as long."""
    from services.stack.graph import Node

    marks = tmp_path / "marks"
    once = ("import os, sys, time\n"
            f"p = {str(marks)!r}\n"
            "n = len(open(p).read().split()) if os.path.exists(p) else 0\n"
            "open(p, 'a').write(f'{time.monotonic()} ')\n"
            "time.sleep(1.0) if n == 0 else time.sleep(60)\n"
            "sys.exit(1)\n")
    nodes = [Node("crashloop", _py("import sys; sys.exit(3)"), {}), Node("once", _py(once), {})]
    launcher = Launcher(nodes, out=io.StringIO(), restart=True, max_restarts=None)
    launcher.procs["crashloop"].backoff_s = 5.0  # its next wait: 10 s
    launcher.start()
    try:
        assert wait_for(lambda: marks.exists() and len(marks.read_text().split()) == 2, 8), \
            "the other service's restart waited for the crash loop's back-off"
        t = [float(x) for x in marks.read_text().split()]
        assert t[1] - t[0] < 2.5  # 1 s of run, 0.2 s of back-off, a pass of the watcher and a start
        assert launcher.procs["crashloop"].starts == 1
    finally:
        launcher.stop()


def test_stop_waits_for_the_last_lines_of_each_service():
    """What a service prints as it stops (here 3,000 lines; a stack dump of one being killed)
    reaches the terminal before stop() returns."""
    from services.stack.graph import Node

    code = ("import signal, sys, time\n"
            "def bye(*_):\n"
            "    for i in range(3000):\n"
            "        print('line', i)\n"
            "    print('LAST LINE', flush=True)\n"
            "    sys.exit(0)\n"
            "signal.signal(signal.SIGTERM, bye)\n"
            "print('up', flush=True)\n"
            "time.sleep(60)\n")
    out = io.StringIO()
    launcher = Launcher([Node("svc", _py(code), {})], out=out, restart=False)
    launcher.start()
    assert wait_for(lambda: "svc | up" in out.getvalue(), 10), out.getvalue()
    launcher.stop()
    text = out.getvalue()
    assert "svc | LAST LINE" in text and text.count("svc | line ") == 3000


def test_cabbage_up_ends_when_nothing_is_left_to_run(tmp_path):
    import time

    compose = _compose_file(tmp_path, _BROKEN)
    t = time.monotonic()
    out = _cabbage("up", "--compose", str(compose), "--max-restarts", "1", "--duration", "50")
    text = out.stdout + out.stderr
    assert out.returncode == 1, text
    assert time.monotonic() - t < 30, "it waited for --duration with nothing running"
    assert "nothing left to run" in text and "broken gave up after 1 restarts" in text, text


@pytest.mark.parametrize("argv, needle", [
    (["up", "--duration", "-5"], "'-5': give seconds above 0"),
    (["up", "--duration", "nan"], "'nan': give seconds above 0"),
    (["up", "--max-restarts", "-7"], "-7: give 0 or more restarts, or -1 for never give up"),
    (["demo", "--warmup", "-1"], "'-1': give seconds above 0"),
    (["bench", "soak", "--duration", "inf"], "'inf': give seconds above 0"),
    (["bench", "stack", "--duration", "ten"], "'ten' is not a number of seconds"),
])
def test_bad_durations_and_counts_are_named(argv, needle):
    out = _cabbage(*argv, timeout=30)
    assert out.returncode == 2 and needle in out.stderr, out.stdout + out.stderr


def test_a_logs_path_that_is_a_file_and_a_csv_that_is_a_folder_are_named(tmp_path):
    compose = _compose_file(tmp_path, "ok: {command: ['python', '-c', 'pass']}")
    out = _cabbage("up", "--compose", str(compose), "--logs", str(compose), "--duration", "1")
    assert out.returncode == 2 and f"--logs {compose}: cannot make that folder" in out.stderr, out.stderr
    out = _cabbage("bench", "soak", "--csv", str(tmp_path), "--duration", "1", "--every", "1")
    text = " ".join((out.stdout + out.stderr).split())  # rich folds the line at the terminal's width
    assert out.returncode == 2 and f"--csv {tmp_path}: cannot write it (Is a directory)" in text, text


def test_a_hang_up_stops_cabbage_up_and_its_services(tmp_path):
    """An ssh session that drops sends SIGHUP: it stopped `cabbage up` at once and left its
    services to the parent-death signal (no grace, no SIGKILL after it); now it is a clean stop."""
    import subprocess
    import time

    from shared.testing import REPO

    pidfile = tmp_path / "pid"
    child = (f"import os, time; open({str(pidfile)!r}, 'w').write(str(os.getpid())); time.sleep(120)")
    compose = _compose_file(tmp_path, f"svc: {{command: ['python', '-c', {child!r}]}}")
    up = subprocess.Popen([sys.executable, "-m", "shared.cli", "up", "--compose", str(compose)], cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    try:
        assert wait_for(lambda: pidfile.exists() and pidfile.read_text().strip(), 20), "the service never started"
        pid = int(pidfile.read_text())
        up.send_signal(signal.SIGHUP)
        text, _ = up.communicate(timeout=20)
    finally:
        up.kill()
    assert up.returncode == 0, text  # stopped as asked: the service ended by SIGTERM
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and os.path.exists(f"/proc/{pid}"):
        time.sleep(0.1)
    assert not os.path.exists(f"/proc/{pid}")


def test_interpolation_is_composes(tmp_path):
    """Compose's rules, applied to the parsed values: ${VAR-default} only when unset, $$ a dollar,
    $VAR bare, ${VAR:?why} an error; a value with a quote in it stays one value; `- KEY` takes the
    environment the graph is read in."""
    env = {"EMPTY": "", "SET": "v", "QUOTED": 'a"b c'}
    assert [interpolate(t, env) for t in ("${EMPTY:-d}", "${EMPTY-d}", "${UNSET-d}", "$SET/$$SET", "$${SET}")] \
        == ["d", "", "d", "v/$SET", "${SET}"]
    with pytest.raises(GraphError, match=r"\$\{UNSET\} is required: give it"):
        interpolate("${UNSET:?give it}", env)
    # nested defaults and the alternative forms of the Compose Specification
    assert [interpolate(t, env) for t in ("${SET:-${UNSET}}", "${UNSET:-${EMPTY:-deep}}", "${UNSET-$SET}",
                                          "${SET:+on}", "${EMPTY:+on}", "${EMPTY+on}", "${UNSET+on}")] \
        == ["v", "deep", "v", "on", "", "on", ""]
    for bad, why in (("${SET", "without its closing"), ("${SET#x}", "unknown modifier")):
        with pytest.raises(GraphError, match=why):
            interpolate(bad, env)
    compose = tmp_path / "docker-compose.yml"
    compose.write_text(textwrap.dedent("""
        services:
          a:
            # a comment naming ${UNSET:?not an error in a comment}
            command: ["python", "-c", "${QUOTED}", "$$HOME"]
            environment:
              - SET
              - OTHER=${SET-x}
    """))
    (node,) = load_graph(compose, env=env)
    assert node.command == ["python", "-c", 'a"b c', "$HOME"]
    assert node.env == {"SET": "v", "OTHER": "v"}
    compose.write_text("services:\n  a:\n    command: ['${NEED:?set NEED to the robot name}']\n")
    with pytest.raises(GraphError, match=r"docker-compose.yml: \$\{NEED\} is required: set NEED to the robot name"):
        load_graph(compose, env={})


def test_where_this_user_cannot_lock_zenohs_segments_every_service_starts_with_shared_memory_off(monkeypatch, caplog):
    """Said once by the launcher rather than by each service (shared/shm.py), over the graph's own
    CABBAGE_ZENOH_SHM=true (robot.env); where it can lock, the graph's setting stands."""
    from services.stack.graph import Node
    from shared import shm

    show = _py("import os; print('shm', os.environ.get('CABBAGE_ZENOH_SHM'), flush=True)")
    for cap, want in ((shm.LockCapacity(False, "this process may lock 8 MiB"), "false"), (shm.LockCapacity(True, ""), "true")):
        monkeypatch.setattr(shm, "lock_capacity", lambda *a, cap=cap, **k: cap)
        out = io.StringIO()
        launcher = Launcher([Node("a", show, {"CABBAGE_ZENOH_SHM": "true"}), Node("b", show, {})], out=out, restart=False)
        caplog.clear()
        launcher.start()
        try:
            assert wait_for(lambda la=launcher: all(p.exits for p in la.procs.values()), 10)
        finally:
            launcher.stop()
        lines = out.getvalue()
        if want == "false":
            assert "a | shm false" in lines and "b | shm false" in lines, lines
            said = [r.getMessage() for r in caplog.records if "shared memory off for every service" in r.getMessage()]
            assert len(said) == 1 and "8 MiB" in said[0] and "memlock unlimited" in said[0], said
        else:
            assert "a | shm true" in lines and "b | shm None" in lines, lines


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_what_a_service_started_goes_with_it_at_stop_and_when_it_exits():
    """Each service runs in its own session: a child it left (a shell's background job) outlived the
    stack, SIGTERM having gone to the leader alone; and a crashed service's children piled up over
    its restarts."""
    from services.stack.graph import Node

    nodes = [Node("keeps", ["sh", "-c", "sleep 37 & exec sleep 38"], {}),
             Node("dies", ["sh", "-c", "sleep 39 & exit 3"], {})]
    launcher = Launcher(nodes, out=io.StringIO(), restart=False)
    launcher.start()
    try:
        pg_keeps = launcher.pid("keeps")
        pg_dies = launcher.procs["dies"].popen.pid
        assert wait_for(lambda: launcher.procs["dies"].exits, 10)
        assert wait_for(lambda: not _group_alive(pg_dies), 5)  # its sleep 39 went with it
        assert _group_alive(pg_keeps)
    finally:
        launcher.stop(grace=2)
    assert wait_for(lambda: not _group_alive(pg_keeps), 5)  # the background sleep 37 too


def test_a_service_is_stopped_after_those_that_depend_on_it():
    """As compose: the router is signalled once its clients have exited (a detector's leave goes
    out through it), not at the same instant."""
    from services.stack.graph import Node

    slow = ("import signal, sys, time\n"
            "signal.signal(signal.SIGTERM, lambda *a: (time.sleep(1.0), print('client out', time.monotonic(), "
            "flush=True), sys.exit(0)))\n"
            "print('up', flush=True)\n"
            "time.sleep(60)\n")
    base = ("import signal, sys, time\n"
            "signal.signal(signal.SIGTERM, lambda *a: (print('router term', time.monotonic(), flush=True), "
            "sys.exit(0)))\n"
            "print('up', flush=True)\n"
            "time.sleep(60)\n")
    out = io.StringIO()
    launcher = Launcher([Node("router", _py(base), {}), Node("client", _py(slow), {}, depends_on=["router"])],
                        out=out, restart=False)
    launcher.start()
    try:
        assert wait_for(lambda: out.getvalue().count("| up") == 2, 10), out.getvalue()
    finally:
        codes = launcher.stop(grace=5)
    assert codes == {"router": 0, "client": 0}, out.getvalue()
    lines = out.getvalue()
    assert wait_for(lambda: "router term" in out.getvalue(), 3), lines
    t_client = float(out.getvalue().split("client out ")[1].split()[0])
    t_router = float(out.getvalue().split("router term ")[1].split()[0])
    assert t_router >= t_client, out.getvalue()


def test_env_files_read_as_composes_and_a_key_without_a_value_comes_from_the_environment(tmp_path):
    """The rules of docs.docker.com/compose/env-file (their examples), which the graph took loosely:
    an inline comment was part of the value, quotes stayed, `export` was part of the key; and a
    key listed without a value was "" where Compose takes the shell's, or unsets it."""
    (tmp_path / "a.env").write_text(textwrap.dedent("""\
        # a comment
        PLAIN=VAL # comment
        NOT=VAL# not a comment
        DQ="VAL # not a comment"
        DQC="VAL" # comment
        SQ='${OTHER}'
        ESC='Let\\'s go!'
        JSON="{\\"hello\\": \\"json\\"}"
        TAB="some\\tvalue"
        export EXP=1
        REF=${OTHER}/x
        FROMSHELL=file
        GONE=file
        """))
    compose = tmp_path / "docker-compose.yml"
    compose.write_text(textwrap.dedent("""\
        services:
          a:
            command: ["true"]
            env_file: [a.env]
            environment:
              FROMSHELL:
              GONE:
        """))
    (node,) = load_graph(compose, env={"OTHER": "o", "FROMSHELL": "shell"})
    e = node.env
    assert (e["PLAIN"], e["NOT"], e["DQ"], e["DQC"]) == ("VAL", "VAL# not a comment", "VAL # not a comment", "VAL")
    assert (e["SQ"], e["ESC"], e["JSON"], e["TAB"]) == ("${OTHER}", "Let's go!", '{"hello": "json"}', "some\tvalue")
    assert (e["EXP"], e["REF"], e["FROMSHELL"]) == ("1", "o/x", "shell")
    assert "GONE" not in e  # listed without a value, and not in the environment: unset
    (tmp_path / "a.env").write_text("BROKEN='no end\n")
    with pytest.raises(GraphError, match="is not closed"):
        load_graph(compose, env={})


def test_each_service_is_restarted_by_its_own_restart_policy(tmp_path):
    """Every node was treated as unless-stopped: a service marked "no" or on-failure came back after
    exiting 0. Compose's file default is "no"."""
    compose = tmp_path / "docker-compose.yml"
    compose.write_text(textwrap.dedent(f"""\
        services:
          once:
            command: ["{sys.executable}", "-c", "pass"]
          done:
            restart: on-failure
            command: ["{sys.executable}", "-c", "pass"]
          flaky:
            restart: "on-failure:2"
            command: ["{sys.executable}", "-c", "import sys; sys.exit(5)"]
          again:
            restart: always
            command: ["{sys.executable}", "-c", "pass"]
        """))
    nodes = load_graph(compose, env={})
    assert [n.restart for n in nodes] == ["no", "on-failure", "on-failure:2", "always"]
    launcher = Launcher(nodes, out=io.StringIO(), restart=True, max_restarts=None)
    launcher.start()
    try:
        assert wait_for(lambda: launcher.procs["again"].starts >= 3 and len(launcher.procs["flaky"].exits) >= 3, 20)
    finally:
        launcher.stop()
    p = launcher.procs
    assert p["once"].starts == 1 and p["done"].starts == 1  # exited 0: not restarted
    assert p["flaky"].starts == 3 and "gave up after 2 restarts (restart on-failure:2" in p["flaky"].failure
    assert launcher.failures().keys() == {"flaky"}
    compose.write_text("services:\n  a:\n    restart: sometimes\n    command: [\"true\"]\n")
    with pytest.raises(GraphError, match="restart 'sometimes'"):
        load_graph(compose, env={})
