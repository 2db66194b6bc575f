"""``cabbage demo`` and ``cabbage bench stack``: the simulated stack, observed from outside."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from collections import Counter

import numpy as np

from services.stack.graph import GraphError
from services.stack.launcher import Launcher
from services.stack.observe import Observer
from services.stack.run import STOP_SIGNALS, check_log_dir, local_graph
from shared.signals import SignalWatch
from shared.status_cmd import status_lines

log = logging.getLogger("cabbage.demo")


class _Null:
    def write(self, _s: str) -> int:
        return 0

    def flush(self) -> None:
        pass


def _subset(label: str, err_mm: np.ndarray, m: np.ndarray, within_10: bool = False) -> str:
    """``label: share, |err| p50 / p95`` of the observations ``m`` selects (and the share within 10 mm)."""
    if not m.any():
        return f"{label}: none"
    e = err_mm[m]
    tail = f", {np.mean(e <= 10):.0%} within 10 mm" if within_10 else ""
    return f"{label}: {m.mean():.0%}, |err| p50 {np.median(e):.1f} p95 {np.percentile(e, 95):.1f} mm{tail}"


def split_by_truth_slope(err_mm: np.ndarray, slope: np.ndarray) -> str:
    """|err| p50 / p95 where the truth is steady to a pixel of box centre, and where it is not."""
    from services.sim.sim import STEADY_MM_PER_PX

    steady = slope <= STEADY_MM_PER_PX
    return "; ".join((_subset(f"truth moving <= {STEADY_MM_PER_PX:g} mm per px of box centre", err_mm, steady),
                      _subset("steeper or at an edge", err_mm, ~steady)))


def split_by_sigma(err_mm: np.ndarray, sigma_mm: np.ndarray, gates_mm=(3.0, 5.0)) -> str:
    """|err| p50 / p95 and the share within 10 mm of the observations whose published sigma_m (fusion's
    standard error of the range) is within each gate: what a consumer that filters on it gets."""
    return "; ".join(_subset(f"sigma_m <= {g:g} mm", err_mm, sigma_mm <= g, within_10=True) for g in gates_mm)


def _router_port(nodes) -> int:
    """The port of the graph's router (the node running services.router), as rewritten locally."""
    for n in nodes:
        if "services.router" in " ".join(n.command):
            for v in n.env.values():
                if v.startswith("tcp/127.0.0.1:"):
                    return int(v.rsplit(":", 1)[1].split(",")[0])
    raise GraphError("the graph has no router node with a tcp/127.0.0.1:PORT listen endpoint")


def _cpu_seconds(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    except OSError:
        return float("nan")


@contextlib.contextmanager
def observed_stack(args, signals=STOP_SIGNALS, robot: str = "robot1"):
    """Start the sim stack of ``args`` (profiles, --only, --env, --logs...) and an observer on its
    router; yields ``(launcher, bus, observer, stop)``. ``stop`` is set by ``signals``; the stack is
    stopped and the handlers restored on the way out. Shared by the demo, `bench stack` and `bench
    soak`."""
    from shared import blas
    from shared.bus import ZenohBus
    from shared.service import freeze_startup_heap
    from shared.testing import client_settings

    # the observer casts the truth's rays at 10 Hz, as the simulator does: its BLAS as theirs
    blas.limit_threads(blas.threads_from_env())
    profiles = list(args.profile) or ["sim"]
    nodes, _ = local_graph(args, profiles)
    robot = next((n.env.get("CABBAGE_ROBOT") for n in nodes if n.env.get("CABBAGE_ROBOT")), robot)
    port = _router_port(nodes)
    check_log_dir(args.logs)
    stop = threading.Event()
    launcher = Launcher(nodes, out=_Null() if args.quiet else sys.stdout, restart=True, log_dir=args.logs)
    with SignalWatch.stopping(stop, signals):
        launcher.start()
        try:
            with ZenohBus.open(client_settings(port, zenoh_open_timeout_s=60), stop=stop) as bus:
                sim_url = next((n.env.get("CABBAGE_SIM_URL") for n in nodes if n.env.get("CABBAGE_SIM_URL")), None)
                obs = Observer(bus, robot, warmup_s=args.warmup, sim_url=sim_url)
                # the observer stamps each arrival: a full collection over the scene it holds would
                # show up as the stack's latency
                freeze_startup_heap()
                yield launcher, bus, obs, stop
        finally:
            launcher.stop()


def run_stack_and_observe(args):
    """Start the sim stack, observe it for ``args.duration`` s after ``args.warmup``; returns results."""
    from shared.status_cmd import collect

    with observed_stack(args) as (launcher, bus, obs, stop):
        if stop.wait(args.warmup):
            return None
        pid0 = {name: launcher.pid(name) for name in launcher.procs}
        cpu0 = {name: _cpu_seconds(pid) for name, pid in pid0.items()}
        t0 = time.monotonic()
        end = t0 + args.duration
        while not stop.wait(1.0) and time.monotonic() < end:
            obs.score()
        measured_s = time.monotonic() - t0
        obs.close()  # the status queries below and the shutdown are not part of the window
        # per node, keyed by its pid too so that status rows (which know their pid) find theirs
        cpu = {}
        for name in launcher.procs:
            pid = launcher.pid(name)  # a restarted service's CPU clock began again: its share is unknown
            frac = (_cpu_seconds(pid) - cpu0[name]) / measured_s if pid == pid0[name] else float("nan")
            cpu[name] = cpu[pid] = frac
        obs.score()
        return obs, collect(bus, obs.robot, 2.0), cpu, launcher


def _print_report(obs: Observer, statuses, cpu, con) -> None:
    from rich import box
    from rich.table import Table

    # Short headers, no rules between columns, figures never cut: whole at 80 columns (a pipe, ssh).
    t = Table(title="plants: measured position (LiDAR frame) against simulator truth (ray hit through the true box centre), mm",
              box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True,
              caption="err: mean over the plant's n observations; |err|: mean, max")
    for col in ("plant", "stage", "n", "truth x", "y", "z", "err x", "y", "z", "|err|", "max"):
        t.add_column(col, justify="right", no_wrap=True)
    all_err, all_slope, all_sigma = [], [], []
    for pid in sorted(obs.plants):
        sc = obs.plants[pid]
        e = sc.errors_mm()
        all_err.append(e)
        all_slope.append(np.array(sc.slope, dtype=float))
        all_sigma.append(np.array(sc.sigma, dtype=float))
        tr = np.array(sc.truth).mean(0) * 1000
        n = np.linalg.norm(e, axis=1)
        t.add_row(str(pid), f"{sc.stage:.2f}", str(len(e)), *(f"{v:.0f}" for v in tr),
                  *(f"{v:+.1f}" for v in e.mean(0)), f"{n.mean():.1f}", f"{n.max():.1f}")
    con.print(t)
    if all_err:
        e = np.concatenate(all_err)
        mae = np.abs(e).mean(0)
        n = np.linalg.norm(e, axis=1)
        con.print(f"positions: {len(e)} located observations of {len(obs.plants)} plants; MAE x/y/z = "
                  f"{mae[0]:.1f} / {mae[1]:.1f} / {mae[2]:.1f} mm; |err| p50 {np.median(n):.1f} mm, "
                  f"p95 {np.percentile(n, 95):.1f} mm, {np.mean(n <= 10):.0%} within 10 mm")
        con.print(split_by_truth_slope(n, np.concatenate(all_slope)))
        con.print(split_by_sigma(n, np.concatenate(all_sigma)))
    if obs.fusion_err_mm:
        f = np.array(obs.fusion_err_mm)
        mae = np.abs(f).mean(0)
        con.print(f"fusion alone (against the ray through the detected box centre): MAE x/y/z = {mae[0]:.1f} / "
                  f"{mae[1]:.1f} / {mae[2]:.1f} mm, mean x/y/z = {f[:, 0].mean():+.1f} / {f[:, 1].mean():+.1f} / "
                  f"{f[:, 2].mean():+.1f} mm over {len(f)}")
    outside = (f": {obs.n_no_range_outside_fov} of them outside the Mid-40's 38.4 deg circle"
               if obs.sim is not None and obs.n_no_range else "")
    con.print(f"objects: {obs.n_objects} ({obs.n_no_range} without range{outside}; {obs.unmatched} not matched "
              f"to a plant); frames with objects: {obs.frames} at {obs.rate_hz():.1f} Hz")
    if obs.latency_ms:
        lat = np.array(obs.latency_ms)
        con.print(f"end-to-end latency (cloud frame end -> objects received): p50 {np.percentile(lat, 50):.0f} ms, "
                  f"p99 {np.percentile(lat, 99):.0f} ms, max {lat.max():.0f} ms")
    s = Table(title="services")
    s.add_column("service/instance", overflow="fold")
    s.add_column("CPU %", justify="right")
    s.add_column("counters; latency p50/p99 ms", overflow="fold")  # whole at 80 columns too
    for _r, svc, inst, st in statuses:
        s.add_row(f"{svc}/{inst}", f"{100 * cpu.get(st.pid if st else -1, float('nan')):.0f}",
                  status_lines(st) if st else "(no status answer)")
    con.print(s)


def run_demo(args) -> int:
    from rich.console import Console

    con = Console()
    try:
        res = run_stack_and_observe(args)
    except GraphError as exc:
        log.error("%s", exc)
        return 2
    if res is None:
        return 130
    obs, statuses, cpu, launcher = res
    _print_report(obs, statuses, cpu, con)
    return 0 if obs.plants and _stack_held(con, launcher) else 1


def _stack_held(con, launcher: Launcher) -> bool:
    """Print the services that restarted or ended in failure during the run; False if any failed."""
    restarted = {n: p.starts - 1 for n, p in launcher.procs.items() if p.starts > 1}
    if restarted:
        con.print("restarted during the run: " + ", ".join(f"{n} x{c}" for n, c in sorted(restarted.items())))
    failures = launcher.failures()
    for name, why in sorted(failures.items()):
        con.print(f"[red]{name} {why}[/red]")
    return not failures


# The services' own latencies that say where a frame's time goes (see `stage_latencies`).
STAGES = {"detector": ("infer", "frame_to_detections"),
          "fusion": ("frame_in", "detections_in", "fuse", "end_to_end")}


def stage_latencies(statuses) -> str:
    """Where a frame's time goes, from the services' own latencies (the last 1,024 samples each):
    the detector's inference and its image stamp to publish, and when a frame's synced cloud and
    its detections reached fusion (ms after the image's stamp), and fusion's own end to end: cloud
    frame end to the objects' publication, where the observer's figure adds the transport to it
    and its own process's scheduling. ``statuses``: `collect`'s rows."""
    parts = []
    several = Counter(service for _robot, service, _inst, _st in statuses)
    for _robot, service, inst, st in statuses:
        who = f"{service}/{inst}" if several[service] > 1 else service  # replicas (--scale) told apart
        for name in STAGES.get(service, ()) if st is not None else ():
            v = st.latency_ms.get(name)
            if v:
                parts.append(f"{who} {name} p50 {v['p50']:.0f} p99 {v['p99']:.0f} ms")
    # the services' windows start with them, warm-up included: not the observer's measured window
    return ("stages (each service's own latencies since it started): " + "; ".join(sorted(parts))
            if parts else "no stage latencies")


def run_bench_stack(args) -> int:
    from rich.console import Console

    con = Console()
    res = run_stack_and_observe(args)
    if res is None:
        return 130
    obs, statuses, cpu, launcher = res
    lat = np.array(obs.latency_ms)
    if not lat.size:
        con.print("no objects received: nothing to measure")
        return 1
    edges = [0, 20, 40, 60, 80, 100, 150, 200, 300, 500, 1e9]
    hist, _ = np.histogram(lat, edges)
    con.print(f"end-to-end latency over {args.duration:.0f} s, {lat.size} frames, {obs.rate_hz():.1f} Hz")
    for lo, hi, n in zip(edges[:-1], edges[1:], hist):
        label = f"{lo:>4.0f}-{hi:<4.0f} ms" if hi < 1e9 else f">{lo:.0f} ms     "
        con.print(f"  {label} {n:6d} {'#' * int(60 * n / max(hist.max(), 1))}")
    con.print(f"  p50 {np.percentile(lat, 50):.1f} ms, p90 {np.percentile(lat, 90):.1f} ms, "
              f"p99 {np.percentile(lat, 99):.1f} ms")
    con.print("CPU per service (% of one core): "
              + ", ".join(f"{k} {100 * v:.0f}" for k, v in sorted((k, v) for k, v in cpu.items() if isinstance(k, str))))
    con.print(stage_latencies(statuses))
    return 0 if _stack_held(con, launcher) else 1
