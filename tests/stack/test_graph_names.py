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


def _scaled(*items, profiles=("sim",)):
    from services.stack.graph import scale

    return scale(load_graph(COMPOSE, list(profiles), None, env={}), list(items))


def test_scale_runs_replicas_of_the_detector_beside_it():
    nodes = _scaled("detector=3")
    names = [n.name for n in nodes]
    at = names.index("detector")
    assert names[at:at + 3] == ["detector", "detector-2", "detector-3"] and len(names) == 10
    a, b = nodes[at], nodes[at + 1]
    assert a.command == b.command and a.env == b.env and a.env is not b.env and a.depends_on == b.depends_on
    assert b.env["CABBAGE_INSTANCE"] == "auto"  # each process names itself: they share the frames


def test_scale_to_zero_leaves_the_service_out():
    assert "detector" not in [n.name for n in _scaled("detector=0")]


@pytest.mark.parametrize("items, replicas", [
    (("detector=2", "detector=3"), ["detector", "detector-2", "detector-3"]),  # the last one counts, as in Compose
    (("detector=2", "detector=0"), []),
    (("detector=0", "detector=2"), ["detector", "detector-2"]),
    (("detector=2", "detector=1"), ["detector"]),
])
def test_scale_given_twice_for_a_service_takes_the_last(items, replicas):
    """Twice for one service, the replicas were added twice: two nodes called detector-2, one of
    them started and never watched or stopped by the launcher (a review's repro)."""
    names = [n.name for n in _scaled(*items)]
    assert [n for n in names if n.startswith("detector")] == replicas and len(names) == len(set(names))


@pytest.mark.parametrize("item, needle", [
    ("sync-sim=2", "only the processes of the detector share a service's work; 2 of sync-sim would each do all"),
    ("router=2", "2 of router would each do all of it (and fight over its ports"),
    ("mid40-sim=3", "3 of mid40-sim would each do all"),
    ("detectr=2", "no service 'detectr' among those to run (camera-sim, detector, "),
    ("detector", "expected SERVICE=N, N a whole number >= 0"),
    ("detector=-1", "expected SERVICE=N"),
    ("detector=two", "expected SERVICE=N"),
    ("detector=+2", "expected SERVICE=N"),
    ("detector=1_0", "expected SERVICE=N"),
    ("router=0", "camera-sim, detector, fusion-sim, lidar-sim, sim, sync-sim depend on router"),
    ("mid40-sim=0", "lidar-sim depends on mid40-sim"),
])
def test_scale_refuses_what_would_not_work_and_says_why(item, needle):
    with pytest.raises(GraphError) as err:
        _scaled(item)
    assert needle in str(err.value) and repr(item) in str(err.value), err.value


def test_scale_goes_by_the_program_not_by_a_setting_anyone_can_give():
    """--env sync-sim:CABBAGE_INSTANCE=auto made sync-sim pass the check: two processes answered as
    sync/auto (only the detector turns auto into a name), and two routers fought over one port."""
    from services.stack.graph import scale

    nodes = load_graph(COMPOSE, ["sim"], None, env={})
    for n in nodes:
        n.env["CABBAGE_INSTANCE"] = "auto"
    for name in ("sync-sim", "router", "mid40-sim", "lidar-sim"):
        with pytest.raises(GraphError, match="only the processes of the detector"):
            scale(nodes, [f"{name}=2"])
    det = next(n for n in nodes if n.name == "detector")
    det.env["CABBAGE_INSTANCE"] = "gpu"
    with pytest.raises(GraphError, match="would all answer as instance 'gpu'; give them CABBAGE_INSTANCE=auto"):
        scale(nodes, ["detector=2"])


def test_scale_on_the_command_line_is_one_line_too():
    out = subprocess.run([sys.executable, "-m", "shared.cli", "up", "--profile", "sim", "--scale", "sync-sim=2",
                          "--duration", "1"], check=False, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--scale 'sync-sim=2'" in out.stderr.strip().splitlines()[-1], out.stderr
