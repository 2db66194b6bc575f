"""The ``cabbage`` entry point: a user's mistake ends in one line and exit 2, Ctrl-C in 130, a bug
keeps its traceback; every error class of the project is classified one way or the other."""

from __future__ import annotations

import ast
import builtins
import os
import signal
import socket
import threading

import pytest

from shared import cli
from shared.testing import REPO

# Error classes that are not a user's mistake: they reach a command only through a bug.
NOT_USER_ERRORS = {
    "services.fusion.odometry.PoseUnavailable",  # a service-internal lookup miss, handled where raised
    "shared.healthcheck.ReplyError",  # another process's bad status reply: check() makes it the verdict
}


def _run(capsys, argv):
    rc = cli.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _assert_one_line(err: str, prog: str, *needles: str):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: "), err
    for n in needles:
        assert n in lines[0], err


@pytest.fixture
def not_a_checkpoint(tmp_path):
    p = tmp_path / "hostname.pt"
    p.write_text("robot1\n")
    return p


def test_missing_weights_file(capsys, tmp_path):
    import cv2
    import numpy as np

    img = tmp_path / "x.png"
    cv2.imwrite(str(img), np.zeros((8, 8, 3), np.uint8))
    rc, _, err = _run(capsys, ["predict", "--weights", str(tmp_path / "none.pt"), str(img)])
    assert rc == 2
    _assert_one_line(err, "cabbage predict", "none.pt", "no such file")


@pytest.mark.parametrize("argv, prog, needle", [
    (["val", "--weights", str(REPO / "services/detector/weights/scew-yolov8.pt"), "--data", "/nonexistent.yaml"],
     "cabbage val", "/nonexistent.yaml"),
    (["train", "--data", "/nonexistent.yaml"], "cabbage train", "/nonexistent.yaml"),
    (["sim", "ranging", "--csv", "/nonexistent.csv"], "cabbage sim ranging", "/nonexistent.csv"),
    (["lidar", "virtual", "--scene", "bogus://x"], "cabbage lidar virtual", "bogus://x"),
    (["lidar", "virtual", "--status", "dirty_warn"], "cabbage lidar virtual", "--status"),
    (["lidar", "record", "/nonexistent/dir/r.lvx", "--connect-timeout", "30"], "cabbage lidar record",
     "/nonexistent/dir"),
    (["sim", "dataset", "--n", "1", "--out", "/nonexistent/ds", "--split", "0.8,x,0.1"], "cabbage sim dataset",
     "--split"),
])
def test_user_errors_are_one_line_exit_2(capsys, argv, prog, needle):
    rc, _, err = _run(capsys, argv)
    assert rc == 2
    _assert_one_line(err, prog, needle)


def test_unreadable_checkpoint(capsys, not_a_checkpoint):
    rc, _, err = _run(capsys, ["export", "--weights", str(not_a_checkpoint)])
    assert rc == 2
    _assert_one_line(err, "cabbage export", str(not_a_checkpoint))


def test_bus_error_from_a_zenoh_config(capsys, monkeypatch):
    # The farm's config connects to a robot that is not there (TLS to robot1.local).
    monkeypatch.chdir(REPO)
    monkeypatch.setenv("CABBAGE_ZENOH_CONFIG", "deploy/zenoh/farm.json5")
    rc, out, err = _run(capsys, ["status", "--timeout", "0.1"])
    # nothing answers, as for every other way of asking (it was exit 2 and Zenoh's Rust error)
    assert rc == 1 and "Traceback" not in err, out + err
    assert ("no live service found (robot '*'): nothing answers at tls/robot1.local:7448 (the endpoints of "
            "CABBAGE_ZENOH_CONFIG; a client gave up after ") in out, out


def test_a_bad_setting_names_the_variable(capsys, monkeypatch):
    monkeypatch.setenv("CABBAGE_ZENOH_MODE", "bogus")
    rc, _, err = _run(capsys, ["status"])
    assert rc == 2
    _assert_one_line(err, "cabbage status", "CABBAGE_ZENOH_MODE", "'bogus'")


def test_unknown_model_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--model", "foo", "--data", "/nonexistent.yaml"])
    assert e.value.code == 2
    assert "invalid choice: 'foo'" in capsys.readouterr().err


def test_a_bug_keeps_its_traceback(monkeypatch):
    def broken(args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr("shared.status_cmd.run_status", broken)
    with pytest.raises(ZeroDivisionError):
        cli.main(["status"])


def test_verbose_prints_the_traceback_of_a_user_error(capsys):
    rc, _, err = _run(capsys, ["-v", "sim", "ranging", "--csv", "/nonexistent.csv"])
    assert rc == 2
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("cabbage sim ranging: error: ")


def test_ctrl_c_during_record_exits_130_and_keeps_the_file(capsys, tmp_path):
    from services.lidar import protocol as p
    from services.lidar.lvx import LvxReader
    from services.lidar.virtual import VirtualConfig, VirtualMid40
    from shared.testing import free_port

    port = free_port(socket.SOCK_DGRAM)
    out = tmp_path / "rec.lvx"
    before = signal.getsignal(signal.SIGINT)
    with VirtualMid40(VirtualConfig(discovery_addr=("127.0.0.1", port), broadcast_interval_s=0.2)):
        def interrupt():
            # Ctrl-C half a second after the file is opened: the sensor streams 1,000 packets/s
            for _ in range(200):
                if out.exists():
                    break
                threading.Event().wait(0.05)
            threading.Event().wait(0.5)
            os.kill(os.getpid(), signal.SIGINT)

        t = threading.Thread(target=interrupt, daemon=True)
        t.start()
        rc, _, err = _run(capsys, ["lidar", "record", str(out), "--seconds", "60", "--discovery-port", str(port),
                                   "--bind-ip", "127.0.0.1", "--connect-timeout", "5"])
        t.join(5)
    assert rc == 130
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cabbage lidar record: interrupted"), err
    packets = [p.decode_packet(raw) for _, raw in LvxReader(out).packets()]
    assert len(packets) > 100 and f"{len(packets)} packets" in lines[0]
    assert signal.getsignal(signal.SIGINT) is before  # the recording's handler is gone again


def test_ctrl_c_anywhere_else_exits_130(capsys, monkeypatch):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr("shared.status_cmd.run_status", interrupted)
    rc, _, err = _run(capsys, ["status"])
    assert rc == 130 and err.strip() == "cabbage status: interrupted"


def test_subclasses_of_a_user_error_count():
    from services.detector.data import ImageError
    from services.lidar.protocol import MalformedPacket

    assert cli.user_error_message(ImageError("a.png", "empty file")) == "a.png: empty file"
    assert cli.user_error_message(MalformedPacket("truncated", 0, 12)) == "point packet: truncated at byte 0 of 12"
    assert cli.user_error_message(ValueError("x")) is None
    assert cli.user_error_message(KeyError("x")) is None


# ------------------------------------------------------------------ the list of user errors itself
def _project_error_classes() -> tuple[dict[str, list[str]], dict[str, str]]:
    """Dotted name -> base names of every exception class defined in services/ and shared/, and
    module-level aliases (``OldName = NewName``) -> the class's dotted name. Read from the source,
    so no service module has to be imported."""
    classes: dict[str, list[str]] = {}
    assigns: dict[str, str] = {}
    for root in ("services", "shared"):
        for path in sorted((REPO / root).rglob("*.py")):
            mod = ".".join(path.relative_to(REPO).with_suffix("").parts)
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                if isinstance(node, ast.ClassDef):
                    bases = [b.attr if isinstance(b, ast.Attribute) else getattr(b, "id", "") for b in node.bases]
                    classes[f"{mod}.{node.name}"] = bases
            for node in tree.body:
                if (isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name)
                        and isinstance(node.value, ast.Name)):
                    assigns[f"{mod}.{node.targets[0].id}"] = f"{mod}.{node.value.id}"
    short: dict[str, list[str]] = {}
    for name in classes:
        short.setdefault(name.rsplit(".", 1)[1], []).append(name)

    def is_exc(name: str, seen=()) -> bool:
        for b in classes[name]:
            builtin = getattr(builtins, b, None)
            if isinstance(builtin, type) and issubclass(builtin, BaseException):
                return True
            if any(is_exc(c, (*seen, name)) for c in short.get(b, ()) if c not in seen and c != name):
                return True
        return False

    errors = {n: classes[n] for n in classes if is_exc(n)}
    return errors, {a: c for a, c in assigns.items() if c in errors}


def test_every_listed_user_error_exists():
    found, aliases = _project_error_classes()
    missing = sorted(n for n in cli.USER_ERRORS if n not in found and n not in aliases)
    assert not missing, f"{missing}: named in shared.cli.USER_ERRORS, defined nowhere"


def test_every_error_class_is_classified():
    found, aliases = _project_error_classes()
    listed = {aliases.get(n, n) for n in cli.USER_ERRORS}
    short: dict[str, list[str]] = {}
    for name in found:
        short.setdefault(name.rsplit(".", 1)[1], []).append(name)

    def user(name: str) -> bool:
        return name in listed or any(user(c) for b in found[name] for c in short.get(b, ()) if c != name)

    unclassified = sorted(n for n in found if not user(n) and n not in NOT_USER_ERRORS)
    assert not unclassified, (f"{unclassified}: add each to shared.cli.USER_ERRORS (a user's input or setting is "
                              "unusable) or to NOT_USER_ERRORS here (only a bug can raise it)")


def test_an_alias_of_a_user_error_counts():
    from shared.settings import ConfigFileError

    assert cli.user_error_message(ConfigFileError("robot.yaml: not valid YAML")) == "robot.yaml: not valid YAML"
