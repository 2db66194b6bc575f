"""`cabbage up` refuses a profile or --only service the compose file does not have, with the names it
has: a misspelt profile ran only the services without one, a misspelt service ran nothing."""

import subprocess
import sys

import pytest

from services.stack.graph import GraphError, load_graph
from shared.testing import REPO

COMPOSE = REPO / "docker-compose.yml"


@pytest.mark.parametrize("profiles, only, needle", [
    (["robt"], None, "no profile 'robt' (its profiles: gpu, robot, sim)"),
    (["sim"], ["fusoin"], "no service 'fusoin' (its services: router, "),
    ([], ["fusion"], "--only names services outside the active profiles: fusion (profile robot); add --profile"),
])
def test_names_the_file_does_not_have_are_refused(profiles, only, needle):
    with pytest.raises(GraphError) as err:
        load_graph(COMPOSE, profiles, only, env={})
    assert needle in str(err.value), err.value


def test_names_it_has_pass():
    assert [n.name for n in load_graph(COMPOSE, ["robot"], ["router", "fusion"], env={})] == ["router", "fusion"]


def test_the_command_line_says_it_in_one_line():
    out = subprocess.run([sys.executable, "-m", "shared.cli", "up", "--profile", "robt", "--duration", "1"],
                         check=False, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no profile 'robt'" in out.stderr.strip().splitlines()[-1], out.stderr
