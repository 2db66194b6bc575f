"""The whole simulated stack as real processes: virtual Mid-40 over UDP, simulator camera, every
service, one router; positions checked against the simulator's ground truth."""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass

import numpy as np
import pytest

from services.stack.demo import split_by_sigma, split_by_truth_slope, stage_latencies
from shared import keys
from shared.service import wait_for
from shared.status_cmd import collect

pytestmark = pytest.mark.e2e


@dataclass
class Window:
    """What the observer saw during one window of the running stack."""

    rate: float  # Objects messages per second
    lat: np.ndarray  # end-to-end latency, ms
    errs: np.ndarray  # |position - truth| of the matched located objects, mm
    fusion_alone: np.ndarray  # |position - the ray through the detected box centre's hit|, mm
    unmatched: int  # located objects more than the observer's gate (50 mm) from every plant
    slope: np.ndarray  # mm per pixel of box centre of each matched object's truth
    sigma: np.ndarray  # the sigma_m fusion published with each matched object, mm

    def report(self) -> str:
        def pct(a, q):
            return np.percentile(a, q) if a.size else float("nan")

        share = self.unmatched / max(self.unmatched + self.errs.size, 1)
        return (f"rate {self.rate:.1f} Hz, latency p50 {pct(self.lat, 50):.0f} ms p99 {pct(self.lat, 99):.0f} ms, "
                f"{self.errs.size} located and matched, {self.unmatched} unmatched ({share:.0%}), |err| p50 "
                f"{pct(self.errs, 50):.1f} mm p95 {pct(self.errs, 95):.1f} mm (against the ray through the detected "
                f"box centre: p50 {pct(self.fusion_alone, 50):.1f} p95 {pct(self.fusion_alone, 95):.1f} mm); "
                + split_by_truth_slope(self.errs, self.slope) + "; " + split_by_sigma(self.errs, self.sigma))


def _window(stack, seconds: float) -> Window:
    obs = stack.observer
    obs.score()
    with obs._lock:
        n_lat, n_t, n_f, n_u = len(obs.latency_ms), len(obs.frame_times), len(obs.fusion_err_mm), obs.unmatched
    errs0 = {pid: len(sc.measured) for pid, sc in obs.plants.items()}
    t0 = time.monotonic()
    time.sleep(seconds)
    window_s = time.monotonic() - t0
    obs.score()
    with obs._lock:
        lat = np.array(obs.latency_ms[n_lat:])
        times = np.array(obs.frame_times[n_t:])
        fusion_alone = np.linalg.norm(np.array(obs.fusion_err_mm[n_f:]).reshape(-1, 3), axis=1)
        unmatched = obs.unmatched - n_u
    errs = [np.linalg.norm(sc.errors_mm()[errs0.get(pid, 0):], axis=1) for pid, sc in obs.plants.items()]
    errs = np.concatenate([e for e in errs if e.size]) if errs else np.zeros(0)
    slope = [np.array(sc.slope[errs0.get(pid, 0):], dtype=float) for pid, sc in obs.plants.items()]
    slope = np.concatenate(slope) if slope else np.zeros(0)
    sigma = [np.array(sc.sigma[errs0.get(pid, 0):], dtype=float) for pid, sc in obs.plants.items()]
    sigma = np.concatenate(sigma) if sigma else np.zeros(0)
    rate = len(times) / window_s  # over the window: a stall in it counts
    return Window(rate, lat, errs, fusion_alone, unmatched, slope, sigma)


def test_objects_flow_and_land_on_the_plants(stack):
    """Default run: the whole pipeline delivers located objects that match the simulator's plants.

    The bounds catch wiring faults (a wrong frame, calibration, clock or scale puts objects 100 mm
    and more off, or stops them); the issue's targets are checked by the slow test below.
    """
    w = _window(stack, 10.0)
    report = w.report()
    print(report)
    assert w.errs.size > 20, report + "\n" + stack.logs()
    # Most located objects land on a plant (the demo: about 10 % do not, boxes whose centre ray
    # meets soil or a neighbour), and those that do are centimetre-close (the demo: p50 about 7 mm):
    # a frame, calibration or clock fault moves them 100 mm and more, out of the 50 mm gate.
    assert w.unmatched <= 0.25 * (w.unmatched + w.errs.size), report
    assert np.median(w.errs) <= 20.0, report
    # the rate and latency bounds are loose: CI machines are slower and busier than the robot
    assert w.rate >= 3.0, report
    assert w.lat.size and np.percentile(w.lat, 50) <= 1000.0, report


@pytest.mark.slow
def test_objects_at_10_hz_with_end_to_end_p99_within_200_ms(stack):
    """The issue's rate and latency targets: >= 9 Hz, cloud frame end -> objects p99 <= 200 ms."""
    w = _window(stack, 15.0)
    report = w.report() + "\n" + stage_latencies(collect(stack.bus, stack.robot, 2.0))
    print(report)
    assert w.errs.size > 20, report + "\n" + stack.logs()
    assert w.rate >= 9.0, report
    assert np.percentile(w.lat, 99) <= 200.0, report


@pytest.mark.slow
def test_positions_within_10_mm_of_truth(stack):
    """The issue's accuracy target, read strictly: 95 % of the located plants within 10 mm of the
    simulator's ray-hit truth (objects more than 50 mm from every plant are not matched; the report
    counts them). Not met: a run gives p95 about 30 mm, p50 about 8 mm (session 4); with the
    simulator's own boxes and no range noise fusion is still p95 about 30 mm on these leafy plants,
    and where the truth itself moves more than 3 mm per pixel of box centre the tail is 50 mm
    (docs/fusion.md, "On the field, while driving"). The report adds what the objects whose published
    sigma_m is within 3 mm give (session 5: about a fifth of them, p95 10.1-14.6 mm, 88-95 % within
    10 mm; the rest of their error is the detector's box centre). Range noise alone sets a floor:
    a median of each box's own points with the Mid-40's 2 cm per point lands within 10 mm for about
    94 % of the boxes (session 6, docs/fusion.md). Kept as the target, outside the default run."""
    w = _window(stack, 15.0)
    report = w.report()
    print(report)
    assert w.errs.size > 20, report + "\n" + stack.logs()
    assert np.percentile(w.errs, 95) <= 10.0, report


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
