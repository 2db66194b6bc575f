"""The truth publisher refuses a scene URL that makes no field in one line naming it, not a traceback."""

import subprocess
import sys

import pytest

from shared.testing import REPO, peer_env


@pytest.mark.parametrize("url, needle", [
    ("sim://feld", "'sim://feld': unknown scene 'feld' (have: field)"),
    ("sim://field?fps=abc", "'sim://field?fps=abc': could not convert"),
    # parsed, then numpy refused them while the scene was built: a traceback and exit 1
    ("sim://field?seed=-1&length=3", "seed"),
    ("sim://field?weeds=inf&length=3", "weeds_per_m2"),
])
def test_a_bad_scene_url_is_one_line_exit_2(url, needle):
    proc = subprocess.run([sys.executable, "-m", "services.sim"], check=False, cwd=REPO,
                          env=peer_env(CABBAGE_SIM_URL=url, CABBAGE_ROBOT="simerr"),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("sim: sim config url: ") and needle in last and last.endswith("(CABBAGE_SIM_URL)"), last
