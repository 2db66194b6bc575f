"""The camera process refuses a source that cannot work with one line naming it, not a traceback."""

import subprocess
import sys

import pytest

from shared.testing import REPO, peer_env


@pytest.mark.parametrize("source, needle", [
    ("{tmp}/no-such-clip.mp4", "no-such-clip.mp4 is not a file: it does not exist"),
    ("bogus://x", "'bogus://x': not a device index"),
])
def test_unusable_source_is_one_line_exit_2(tmp_path, source, needle):
    env = peer_env(CABBAGE_SOURCE=source.format(tmp=tmp_path), CABBAGE_ROBOT="camerr")
    proc = subprocess.run([sys.executable, "-m", "services.camera"], check=False, cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("camera: camera source ") and needle in last and "CABBAGE_SOURCE" in last, proc.stderr
