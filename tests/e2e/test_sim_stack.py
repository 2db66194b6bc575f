"""The whole simulated stack as real processes: virtual Mid-40 over UDP, simulator camera, every
service, one router; positions checked against the simulator's ground truth."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from shared import keys
from shared.service import wait_for

pytestmark = pytest.mark.e2e


def _window(stack, seconds: float):
    obs = stack.observer
    obs.score()
    with obs._lock:
        n_lat, n_t, n_f = len(obs.latency_ms), len(obs.frame_times), len(obs.fusion_err_mm)
    errs0 = {pid: len(sc.measured) for pid, sc in obs.plants.items()}
    time.sleep(seconds)
    obs.score()
    with obs._lock:
        lat = np.array(obs.latency_ms[n_lat:])
        times = np.array(obs.frame_times[n_t:])
        fusion_alone = np.linalg.norm(np.array(obs.fusion_err_mm[n_f:]).reshape(-1, 3), axis=1)
    errs = [np.linalg.norm(sc.errors_mm()[errs0.get(pid, 0):], axis=1) for pid, sc in obs.plants.items()]
    errs = np.concatenate([e for e in errs if e.size]) if errs else np.zeros(0)
    rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 else 0.0
    return rate, lat, errs, fusion_alone


def _report(rate, lat, errs, fa) -> str:
    """One line: rate, latency, |err| against the truth, and against the ray through the detected
    box centre (fusion alone: the difference is what the detector's box centres add)."""
    def pct(a, q):
        return np.percentile(a, q) if a.size else float("nan")

    return (f"rate {rate:.1f} Hz, latency p50 {pct(lat, 50):.0f} ms p99 {pct(lat, 99):.0f} ms, {errs.size} located, "
            f"|err| p50 {pct(errs, 50):.1f} mm p95 {pct(errs, 95):.1f} mm (against the ray through the detected box "
            f"centre: p50 {pct(fa, 50):.1f} p95 {pct(fa, 95):.1f} mm)")


def test_objects_flow_and_land_on_the_plants(stack):
    """Default run: the whole pipeline delivers located objects that match the simulator's plants.

    The bounds catch wiring faults (a wrong frame, calibration, clock or scale puts objects 100 mm
    and more off, or stops them); the issue's targets are checked by the slow test below.
    """
    rate, lat, errs, fa = _window(stack, 10.0)
    report = _report(rate, lat, errs, fa)
    print(report)
    assert errs.size > 20, report + "\n" + stack.logs()
    assert rate >= 3.0, report
    assert np.median(errs) <= 30.0, report
    assert lat.size and np.percentile(lat, 50) <= 1000.0, report


@pytest.mark.slow
def test_objects_at_10_hz_with_end_to_end_p99_within_200_ms(stack):
    """The issue's rate and latency targets: >= 9 Hz, cloud frame end -> objects p99 <= 200 ms."""
    rate, lat, errs, fa = _window(stack, 15.0)
    report = _report(rate, lat, errs, fa)
    print(report)
    assert errs.size > 20, report + "\n" + stack.logs()
    assert rate >= 9.0, report
    assert np.percentile(lat, 99) <= 200.0, report


@pytest.mark.slow
def test_positions_within_10_mm_of_truth(stack):
    """The issue's accuracy target, read strictly: 95 % of the located plants within 10 mm of the
    simulator's ray-hit truth (objects more than 50 mm from every plant are not matched)."""
    rate, lat, errs, fa = _window(stack, 15.0)
    report = _report(rate, lat, errs, fa)
    print(report)
    assert errs.size > 20, report + "\n" + stack.logs()
    assert np.percentile(errs, 95) <= 10.0, report


def test_detector_killed_resumes_within_5_s_and_nothing_else_restarts(stack):
    before = {n: p.starts for n, p in stack.launcher.procs.items()}
    os.kill(stack.launcher.pid("detector"), signal.SIGKILL)
    t_kill = time.monotonic()
    assert wait_for(lambda: stack.launcher.procs["detector"].starts == before["detector"] + 1, 5)
    time.sleep(0.5)
    resumed = stack.wait_objects(10, after=time.monotonic())
    elapsed = (time.monotonic() - t_kill)
    assert resumed is not None and elapsed <= 5.0 + 0.6, f"objects resumed {elapsed:.1f} s after the kill"
    after = {n: p.starts for n, p in stack.launcher.procs.items()}
    assert {n: after[n] - before[n] for n in after if n != "detector"} == {n: 0 for n in after if n != "detector"}


def test_router_restart_every_service_reconnects(stack):
    services = sorted({keys.parse_alive(k)[1] for k in stack.bus.alive(keys.all_alive(stack.robot), 2.0)})
    os.kill(stack.launcher.pid("router"), signal.SIGKILL)
    assert wait_for(lambda: stack.launcher.procs["router"].starts >= 2 and stack.launcher.alive()["router"], 10)
    t0 = time.monotonic()
    assert stack.wait_objects(30, after=t0) is not None, "no objects after the router restart\n" + stack.logs()

    def all_back() -> bool:
        now = {keys.parse_alive(k)[1] for k in stack.bus.alive(keys.all_alive(stack.robot), 1.0)}
        return set(services) <= now

    assert wait_for(all_back, 20, 0.5), services
    assert all(p.starts == 1 for n, p in stack.launcher.procs.items() if n not in ("router", "detector"))
