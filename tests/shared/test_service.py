

def test_warn_every_logs_a_repeating_fault_once_per_period_and_says_what_it_left_out(caplog):
    from shared.fakebus import FakeBus
    from shared.service import Service
    from shared.settings import ServiceSettings

    svc = Service("probe", ServiceSettings(), FakeBus())
    with caplog.at_level("WARNING", logger="cabbage.probe"):
        for i in range(5):
            svc.warn_every("k", 60.0, "fault %d", i)
        svc.warn_every("other", 60.0, "another fault")
        svc._quiet.last["k"][0] -= 61.0  # the period has passed
        svc.warn_every("k", 60.0, "fault %d", 5)
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == ["fault 0", "another fault", "fault 5 (4 more like it in the last 60 s not logged)"]


def _dying_main(svc):
    def work():
        svc.stats.inc("ticks")
        raise RuntimeError("bug in the worker loop")

    svc.thread(work, "boom")


def test_a_worker_that_dies_stops_the_service_with_an_error_code_and_fails_the_healthcheck(caplog):
    import threading

    from shared.fakebus import FakeBus
    from shared.healthcheck import verdict
    from shared.service import EXIT_WORKER_DIED, serve
    from shared.settings import ServiceSettings

    seen = []
    stop = threading.Event()
    # a safety net only: the dying worker must stop the service long before this fires
    timer = threading.Timer(10.0, stop.set)
    timer.start()
    try:
        with caplog.at_level("INFO", logger="cabbage.probe"):
            rc = serve("probe", ServiceSettings(), _dying_main, bus=FakeBus(), ready=seen.append, stop_event=stop)
    finally:
        timer.cancel()
    assert rc == EXIT_WORKER_DIED != 0
    errors = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "worker boom died" in errors[0].getMessage()
    assert errors[0].exc_info and "bug in the worker loop" in str(errors[0].exc_info[1])
    st = seen[0].status()
    assert st.counters["thread_errors"] == 1
    assert st.info["failed_workers"] == {"boom": "RuntimeError: bug in the worker loop"}
    ok, why = verdict("k", st)
    assert not ok and "worker boom died: RuntimeError: bug in the worker loop" in why


def test_healthcheck_verdict_is_healthy_without_thread_errors():
    from shared.healthcheck import verdict
    from shared.schemas import Status

    ok, why = verdict("k", Status(service="x", instance="0", robot="r", pid=1, uptime_s=3.0, counters={"a": 1}))
    assert ok and "thread_errors=0" in why


def test_a_service_process_whose_worker_dies_exits_non_zero(tmp_path):
    import subprocess
    import sys

    from shared.testing import REPO, peer_env

    env = peer_env(PROBE_FAIL_AFTER="3", CABBAGE_ROBOT="probebot")
    out = subprocess.run([sys.executable, "-m", "tests.shared.probe_service"], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=30, check=False)
    assert out.returncode == 1, out.stderr
    assert out.stderr.count(" ERROR ") == 1 and "Traceback" in out.stderr, out.stderr
    assert "probe failed on purpose after 3 ticks" in out.stderr
    assert "stopped because worker probe-loop died" in out.stderr


_FREEZE_PROBE = """
import gc, json, sys, threading
from shared.fakebus import FakeBus
from shared.service import serve
from shared.settings import ServiceSettings

held = []
seen = {}
stop = threading.Event()

def main(svc):
    # what a service builds at its start: a model, a scene (containers the collector tracks)
    held.extend([i] for i in range(200_000))

def ready(svc):
    seen["frozen"] = gc.get_freeze_count()
    seen["scanned"] = len(gc.get_objects())  # what a full collection still walks
    stop.set()

rc = serve("probe", ServiceSettings(), main, bus=FakeBus(), ready=ready, stop_event=stop)
print(json.dumps(dict(seen, rc=rc, held=len(held))))
"""


def test_the_runner_takes_a_services_startup_heap_out_of_the_collectors_scans():
    """What a service built at its start (torch, the model, the scene: 185,000 objects in the
    detector) is frozen before it runs, so the cyclic collector's full passes, which hold the GIL
    and stopped every worker of the detector for 42-64 ms each, walk only what came later. In a
    process of its own: freezing is for the whole interpreter."""
    import json
    import subprocess
    import sys

    from shared.testing import REPO

    out = subprocess.run([sys.executable, "-c", _FREEZE_PROBE], cwd=REPO, capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert seen["rc"] == 0 and seen["held"] == 200_000
    assert seen["frozen"] >= 200_000, seen
    assert seen["scanned"] < 20_000, seen  # without the freeze: over 200,000
