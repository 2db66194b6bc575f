"""A bad value on the command line is one line naming the option and the reason, exit status 2,
before anything is started or computed (never a traceback, never a busy loop)."""

from __future__ import annotations

import socket

import pytest

from shared.cli import main


def _run(capsys, *argv):
    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse's usage errors
        rc = exc.code
    err = capsys.readouterr().err.strip()
    return rc, err.splitlines()[-1] if err else ""


@pytest.mark.parametrize("argv, needle", [
    (("status", "--robot", ""), "argument --robot: '': a robot name holds only"),
    (("status", "--robot", "x/**"), "argument --robot: 'x/**': a robot name holds only"),
    (("status", "--timeout", "-1"), "argument --timeout: '-1': give seconds above 0"),
    (("status", "--timeout", "nan"), "argument --timeout: 'nan': give seconds above 0"),
    (("farm", "--connect", "tls/127.0.0.1:1", "--refresh", "0"), "argument --refresh: '0': give seconds above 0"),
    (("farm", "--connect", "tls/127.0.0.1:1", "--duration", "-2"), "argument --duration: '-2'"),
    (("farm", "--connect", "tls/127.0.0.1:1", "--retry-max", "-1"), "argument --retry-max: '-1'"),
    (("lidar", "virtual", "--cmd-port", "70000"), "argument --cmd-port: '70000': a port is 0 (a free one) to 65535"),
    (("lidar", "virtual", "--ip", "notanip"), "argument --ip: 'notanip': not an IPv4 address"),
    (("lidar", "virtual", "--discovery", "nothing"), "argument --discovery: 'nothing': expected HOST:PORT"),
    (("lidar", "virtual", "--duration", "-1"), "argument --duration: '-1': give seconds above 0"),
    (("sim", "render", "--out", "x.png", "--scale", "0"), "argument --scale: '0': give a factor from 0.05 to 2"),
    (("sim", "render", "--out", "x.png", "--quality", "200"), "argument --quality: '200': a JPEG quality is 0 to 100"),
    (("sim", "render", "--out", "x.png", "--stage", "5"), "--stage 5.0: Input should be less than or equal to 1"),
    (("sim", "render", "--out", "x.png", "--length", "0"), "--length 0.0: Input should be greater than 2"),
    (("sim", "ranging", "--out", "/no-such-folder/r.json"), "--out /no-such-folder/r.json: no folder /no-such-folder"),
])
def test_a_bad_value_is_one_line_naming_the_option(capsys, argv, needle):
    rc, last = _run(capsys, *argv)
    assert rc == 2 and needle in last, last


def test_a_virtual_sensor_on_a_taken_port_or_a_foreign_address_says_so(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        rc, last = _run(capsys, "lidar", "virtual", "--cmd-port", str(port), "--duration", "1")
    assert rc == 2 and f"cannot bind the virtual sensor to 127.0.0.1:{port}: Address already in use" in last, last
    assert "--cmd-port 0 takes a free one" in last
    # 192.0.2.0/24 is for documentation: no host has it
    rc, last = _run(capsys, "lidar", "virtual", "--ip", "192.0.2.7", "--duration", "1")
    assert rc == 2 and "cannot bind the virtual sensor to 192.0.2.7:65000" in last and "--ip" in last, last


def test_a_png_preview_is_written_without_a_jpeg_option(tmp_path, capfd):
    out = tmp_path / "x.png"
    assert main(["sim", "render", "--out", str(out), "--scale", "0.1", "--length", "3"]) == 0
    assert out.stat().st_size > 0
    assert "unsupported key" not in capfd.readouterr().err
