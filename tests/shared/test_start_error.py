"""A file or source a service's settings name that cannot serve ends the service in one line and
exit 2, the code of bad settings (1 is a worker that died), whichever service it is."""

import logging
import signal

from threadpoolctl import threadpool_limits

from shared.service import EXIT_BAD_SETTINGS, StartError, run_main
from shared.settings import ServiceSettings
from shared.testing import peer_env


def test_start_error_is_one_line_and_exit_2(capsys, monkeypatch):
    for k, v in peer_env(CABBAGE_ROBOT="starterr").items():
        if k.startswith("CABBAGE_"):
            monkeypatch.setenv(k, v)

    def main(svc):
        raise StartError("bad calibration: /x/camera_info.yaml: cannot read (CABBAGE_CAMERA_INFO)")

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    handlers, level = logging.root.handlers[:], logging.root.level
    try:
        with threadpool_limits(limits=None):  # and the BLAS pool run_main caps, pytest's own again
            rc = run_main("probe", ServiceSettings, main, argv=[])
    finally:  # run_main installs the service's handlers: pytest's own come back
        for sig, handler in before.items():
            signal.signal(sig, handler)
        # and its logging: a handler on this test's captured stderr, closed after it, would fail
        # every later test's log line ("I/O operation on closed file" in tests/cli/test_errors.py)
        for h in set(logging.root.handlers) - set(handlers):
            h.close()
        logging.root.handlers[:] = handlers
        logging.root.setLevel(level)
    assert rc == EXIT_BAD_SETTINGS == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "probe: bad calibration: /x/camera_info.yaml: cannot read (CABBAGE_CAMERA_INFO)"
