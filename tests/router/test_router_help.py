"""The router's --help lists only the settings it reads; the bus settings its JSON5 file replaces are
named as not applying (they were listed with defaults such as mode 'peer')."""

import subprocess
import sys

from services.router.cli import IGNORED
from shared.testing import REPO


def test_help_leaves_out_what_the_json5_file_decides():
    out = subprocess.run([sys.executable, "-m", "services.router", "--help"], check=True, cwd=REPO,
                         capture_output=True, text=True, timeout=60).stdout
    note, _, table = out.partition("settings (environment variables, or keys of the --settings YAML file):\n")
    listed = {line.split()[0] for line in table.splitlines() if line.strip()}
    assert {"CABBAGE_ZENOH_LISTEN", "CABBAGE_TLS_DIR", "CABBAGE_ROUTER_CONFIG", "CABBAGE_ROBOT"} <= listed
    for field in IGNORED:
        var = f"CABBAGE_{field.upper()}"
        assert var not in listed and var in " ".join(note.split()), out
