"""``cabbage bench soak``: the simulated stack for a long while, sampled at a fixed interval.

What a day on the robot would show and a 30 s demo cannot: memory that grows, a rate or latency
that drifts, positions that slide as the LiDAR's clock conversion ages, counters of lost or late
messages that creep up, services that restart. Each interval gives one row (printed, and written
to ``--csv``): per service its resident memory, CPU and restarts, and the stack's rate, end-to-end
latency and position error against the simulator's truth in that interval alone.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.stack.demo import _cpu_seconds, observed_stack
from services.stack.launcher import Launcher
from services.stack.observe import Observer
from shared.argtypes import seconds, seconds_or_zero

log = logging.getLogger("cabbage.soak")

# status counters whose growth means something was lost, late, refused or redone
LOSS_WORDS = ("drop", "late", "expired", "overflow", "incomplete", "lost", "rejected", "error", "missing",
              "timeout", "reconnect", "unmatched", "nonfinite", "invalid", "bad")


# below this a slope in MiB per hour is a few pages of noise scaled up: reported, not judged
JUDGE_GROWTH_AFTER_S = 600.0


def memory_mb(pid: int) -> tuple[float, float]:
    """Resident memory of ``pid`` in MiB: all of it, and its anonymous part (heap, arrays, arenas),
    NaN for both when it is gone. The anonymous part is what a leak grows; the rest is library
    code paged in as new paths run, and pages the kernel reclaims under memory pressure."""
    rss = anon = float("nan")
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) / 1024.0
                elif line.startswith("RssAnon:"):
                    anon = int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return rss, anon


def loss_counters(counters: dict[str, int]) -> dict[str, int]:
    """The counters of one status whose names say something was lost, late or refused."""
    return {k: v for k, v in counters.items() if any(w in k.lower() for w in LOSS_WORDS)}


def growth_per_hour(t_s: np.ndarray, v: np.ndarray) -> float:
    """Least-squares slope of ``v`` over ``t_s`` (seconds), per hour; NaN with fewer than 3 samples.
    The first quarter of the samples is left out: caches, allocator pools and the model's first
    runs fill there, which is start-up, not a leak."""
    return growth_fit(t_s, v)[0]


def growth_fit(t_s: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """`growth_per_hour` and the standard error of that slope, per hour (NaN where there are too
    few samples for either). A service whose memory swings by megabytes from one sample to the next
    (fusion's accumulated cloud follows the scene) has a slope of tens of MiB/h over a quarter of an
    hour from the swings alone: the error says how far the slope can be trusted."""
    ok = np.isfinite(v)
    t, v = t_s[ok], v[ok]
    skip = len(t) // 4
    t, v = t[skip:], v[skip:]
    if len(t) < 3 or t[-1] <= t[0]:
        return float("nan"), float("nan")
    (slope, icpt) = np.polyfit(t, v, 1)
    resid = v - (slope * t + icpt)
    sxx = float(np.sum((t - t.mean()) ** 2))
    se = float(np.sqrt(np.sum(resid**2) / (len(t) - 2) / sxx))  # 3+ samples over a span: sxx > 0
    return float(slope * 3600.0), se * 3600.0


@dataclass
class Interval:
    """One sample of the running stack."""

    t_s: float  # seconds since the measured run began (end of this interval)
    rate_hz: float
    frames: int
    lat_p50: float
    lat_p99: float
    located: int
    err_p50: float
    err_p95: float
    within_10: float
    load1: float  # the host's 1-minute load average at the end of the interval (a busy host explains a slow one)
    rss: dict[str, float] = field(default_factory=dict)
    anon: dict[str, float] = field(default_factory=dict)  # the anonymous part of rss (see memory_mb)
    cpu: dict[str, float] = field(default_factory=dict)  # share of one core over the interval
    restarts: dict[str, int] = field(default_factory=dict)  # since the run began
    losses: dict[str, int] = field(default_factory=dict)  # "service.counter" -> value since start

    def row(self) -> dict[str, object]:
        r: dict[str, object] = {"t_s": round(self.t_s, 1), "rate_hz": round(self.rate_hz, 2), "frames": self.frames,
                                "latency_p50_ms": round(self.lat_p50, 1), "latency_p99_ms": round(self.lat_p99, 1),
                                "located": self.located, "err_p50_mm": round(self.err_p50, 2),
                                "err_p95_mm": round(self.err_p95, 2), "within_10mm": round(self.within_10, 3),
                                "load1": round(self.load1, 2)}
        for n in sorted(self.rss):
            r[f"{n}.rss_mb"] = round(self.rss[n], 1)
            r[f"{n}.anon_mb"] = round(self.anon.get(n, float("nan")), 1)
            r[f"{n}.cpu"] = round(self.cpu.get(n, float("nan")), 3)
            r[f"{n}.restarts"] = self.restarts.get(n, 0)
        return r


def _take(obs: Observer) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Latencies, frame times and position errors since the last call; the observer is emptied so
    that hours of objects do not pile up in this process."""
    obs.score()
    with obs._lock:
        lat, times = np.array(obs.latency_ms), np.array(obs.frame_times)
        obs.latency_ms, obs.frame_times = [], []
        plants, obs.plants = obs.plants, type(obs.plants)(obs.plants.default_factory)
        obs.fusion_err_mm = []
    errs = [np.linalg.norm(sc.errors_mm(), axis=1) for sc in plants.values() if sc.measured]
    return lat, times, np.concatenate(errs) if errs else np.zeros(0)


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def run_soak(args) -> int:
    from rich.console import Console

    from shared.status_cmd import collect

    con = Console()
    if not (args.every > 0 and args.duration >= args.every):
        con.print(f"--every must be > 0 and --duration at least --every (got --every {args.every:g}, "
                  f"--duration {args.duration:g})")
        return 2
    if args.csv is not None:
        try:  # a CSV that cannot be written is said now, not an hour into the run
            args.csv.parent.mkdir(parents=True, exist_ok=True)
            with open(args.csv, "a"):  # a folder of that name fails here too
                pass
        except OSError as exc:
            con.print(f"--csv {args.csv}: cannot write it ({exc.strerror or exc})")
            return 2
    rows: list[Interval] = []
    writer = None
    with contextlib.ExitStack() as files, \
            observed_stack(args) as (launcher, bus, obs, stop):
        if stop.wait(args.warmup):
            return 130
        _take(obs)
        starts0 = {n: p.starts for n, p in launcher.procs.items()}
        pid_prev = {n: launcher.pid(n) for n in launcher.procs}
        cpu_prev = {n: _cpu_seconds(pid) for n, pid in pid_prev.items()}
        t0 = t_prev = time.monotonic()
        n_int = max(1, round(args.duration / args.every))
        log.info("soak: %d intervals of %.0f s (%.0f s); Ctrl-C ends it early with the summary so far",
                 n_int, args.every, n_int * args.every)
        for i in range(n_int):
            end = t0 + (i + 1) * args.every
            # scored each second, as the demo does: a minute of objects scored at once (their
            # box-centre rays cast into the scene) took this process a burst of CPU that the
            # stack beside it paid for in latency
            while not stop.is_set() and time.monotonic() < end:
                stop.wait(min(1.0, max(0.0, end - time.monotonic())))
                obs.score()
            if stop.is_set():
                break
            now = time.monotonic()
            lat, times, errs = _take(obs)
            pid_now = {n: launcher.pid(n) for n in launcher.procs}
            cpu_now = {n: _cpu_seconds(pid) for n, pid in pid_now.items()}
            mem = {n: memory_mb(launcher.pid(n)) for n in launcher.procs}
            statuses = collect(bus, obs.robot, 2.0)
            # per instance: the CPU and GPU detectors of one robot both answer as "detector"
            losses = {f"{svc}/{inst}.{k}": v for _r, svc, inst, st in statuses if st is not None
                      for k, v in loss_counters(st.counters).items()}
            iv = Interval(
                t_s=now - t0, frames=len(times),
                rate_hz=len(times) / (now - t_prev),  # over the interval: a stall in it shows
                lat_p50=_pct(lat, 50), lat_p99=_pct(lat, 99), located=int(errs.size),
                err_p50=_pct(errs, 50), err_p95=_pct(errs, 95),
                within_10=float(np.mean(errs <= 10.0)) if errs.size else float("nan"),
                load1=os.getloadavg()[0],
                rss={n: m[0] for n, m in mem.items()}, anon={n: m[1] for n, m in mem.items()},
                # a restarted service's CPU clock starts again: its interval share is unknown
                cpu={n: (cpu_now[n] - cpu_prev[n]) / (now - t_prev) if pid_now[n] == pid_prev[n] else float("nan")
                     for n in launcher.procs},
                restarts={n: p.starts - starts0[n] for n, p in launcher.procs.items()},
                losses=losses)
            cpu_prev, pid_prev, t_prev = cpu_now, pid_now, now
            rows.append(iv)
            if args.csv is not None:
                if writer is None:
                    fh = files.enter_context(open(args.csv, "w", newline=""))
                    writer = csv.DictWriter(fh, fieldnames=list(iv.row()), extrasaction="ignore")
                    writer.writeheader()
                writer.writerow(iv.row())
                fh.flush()
            rss_total = sum(v for v in iv.rss.values() if np.isfinite(v))
            con.print(f"[{i + 1}/{n_int}] {iv.t_s:6.0f} s: {iv.rate_hz:4.1f} Hz, latency p50 {iv.lat_p50:.0f} "
                      f"p99 {iv.lat_p99:.0f} ms, |err| p50 {iv.err_p50:.1f} p95 {iv.err_p95:.1f} mm "
                      f"({iv.located} located), RSS {rss_total:.0f} MiB, restarts {sum(iv.restarts.values())}, "
                      f"load {iv.load1:.1f}")
    if not rows:
        con.print("no interval completed: nothing to report")
        return 1
    return _summary(con, rows, launcher, args)


def _stat(fn, values: np.ndarray, fmt: str = "{:.0f}") -> str:
    """``fn`` over the finite values, formatted; "n/a" where there are none (no warning)."""
    finite = values[np.isfinite(values)]
    return fmt.format(fn(finite)) if finite.size else "n/a"


def _signed(v: float) -> str:
    return f"{v:+.1f}" if np.isfinite(v) else "n/a"  # too few intervals for a slope


def _summary(con, rows: list[Interval], launcher: Launcher, args) -> int:
    from rich import box
    from rich.table import Table

    t = np.array([r.t_s for r in rows])
    # Few, short columns without rules between them: whole at 80 columns (ssh, a pipe).
    tab = Table(title=f"soak: {len(rows)} intervals of {args.every:.0f} s ({t[-1] / 60:.1f} min)", box=box.SIMPLE_HEAD,
                caption="MiB first->last; growth: least squares over the last 3/4 of the run, ± its standard error")
    tab.add_column("service", no_wrap=True)
    for col in ("RSS MiB", "RSS MiB/h", "anon MiB", "anon MiB/h", "CPU %", "restarts"):
        tab.add_column(col, justify="right", no_wrap=True)
    grew = []
    for n in sorted(rows[0].rss):
        rss = np.array([r.rss.get(n, np.nan) for r in rows])
        anon = np.array([r.anon.get(n, np.nan) for r in rows])
        cpu = np.array([r.cpu.get(n, np.nan) for r in rows])
        g = growth_per_hour(t, rss)
        ga, se = growth_fit(t, anon)
        # a leak is a slope above the limit by more than twice its error: the swings of a short run
        # are not one (a 15 min run put fusion at +20.7 MiB/h with its anonymous memory 139 -> 140)
        if np.isfinite(ga) and ga - 2 * se > args.max_growth and t[-1] >= JUDGE_GROWTH_AFTER_S:
            grew.append(f"{n} {ga:+.1f} ± {se:.1f} MiB/h")
        tab.add_row(n, f"{rss[0]:.0f}->{rss[-1]:.0f}", _signed(g), f"{anon[0]:.0f}->{anon[-1]:.0f}",
                    _signed(ga) + (f"±{se:.0f}" if np.isfinite(se) else ""),
                    _stat(np.mean, 100 * cpu), str(rows[-1].restarts.get(n, 0)))
    con.print(tab)
    rate = np.array([r.rate_hz for r in rows])
    p99 = np.array([r.lat_p99 for r in rows])
    e95 = np.array([r.err_p95 for r in rows])
    if np.all(rate == 0):
        con.print("rate per interval: 0 Hz throughout: no Objects reached the observer (is fusion among the services "
                  "run? --only limits them)")
    else:
        con.print(f"rate per interval: min {np.min(rate):.1f}, median {np.median(rate):.1f} Hz; latency p99 per "
                  f"interval: median {_stat(np.median, p99)}, max {_stat(np.max, p99)} ms; |err| p95 per "
                  f"interval: first {e95[0]:.1f}, last {e95[-1]:.1f}, max {_stat(np.max, e95, '{:.1f}')} mm")
    first, last = rows[0].losses, rows[-1].losses
    crept = {k: v - first.get(k, 0) for k, v in last.items() if v - first.get(k, 0) > 0}
    con.print("loss counters grown since the first interval: "
              + (", ".join(f"{k} +{v}" for k, v in sorted(crept.items())) if crept else "none"))
    restarts = {n: c for n, c in rows[-1].restarts.items() if c}
    problems = []
    if restarts:
        problems.append("restarted: " + ", ".join(f"{n} x{c}" for n, c in sorted(restarts.items())))
    if t[-1] < JUDGE_GROWTH_AFTER_S:
        con.print(f"memory growth not judged: the run is shorter than {JUDGE_GROWTH_AFTER_S / 60:.0f} min")
    if grew:
        problems.append(f"anonymous memory growing faster than {args.max_growth:g} MiB/h (by more than twice the "
                        "slope's error): " + ", ".join(grew))
    if np.min(rate) < args.min_rate:
        problems.append(f"rate below {args.min_rate:g} Hz in {int(np.sum(rate < args.min_rate))} interval(s)")
    failures = launcher.failures()
    if failures:
        problems.append("failed: " + ", ".join(f"{n} ({why})" for n, why in sorted(failures.items())))
    con.print("verdict: " + ("; ".join(problems) if problems else "steady (no restart, no anonymous memory growth clearly over "
                                                                    f"{args.max_growth:g} MiB/h, rate >= {args.min_rate:g} Hz)"))
    if args.csv is not None:
        con.print(f"per-interval rows: {args.csv}")
    return 1 if problems else 0


def register(bench_sub, up_args) -> None:
    b = bench_sub.add_parser(
        "soak", help="the simulated stack for a long run, sampled per interval: memory, CPU, restarts, rate, "
                     "latency, position error, loss counters",
        description="Runs the simulated stack (as `cabbage up --profile sim`) for --duration seconds and "
                    "samples it every --every seconds: each service's resident memory, CPU and restarts, and the "
                    "stack's rate, end-to-end latency and position error against the simulator's truth in that "
                    "interval. Prints a line per interval, writes the rows to --csv, and ends with a summary: "
                    "memory growth per hour (least squares over the last three quarters of the run; the verdict "
                    "reads the anonymous part, heap and arrays, since library pages come and go), the worst "
                    "interval, loss counters that grew. Exits 1 when a service restarted, memory grew faster "
                    "than --max-growth by more than twice the slope's standard error (judged on runs of 10 min or more) or the rate fell below --min-rate. Ctrl-C ends it early with the summary.")
    up_args(b, "sim")
    b.add_argument("--duration", type=seconds, default=3600.0, help="measured seconds (default 3600)")
    b.add_argument("--every", type=seconds, default=60.0, help="seconds per interval (default 60)")
    b.add_argument("--warmup", type=seconds_or_zero, default=10.0, help="seconds ignored at the start (default 10)")
    b.add_argument("--csv", type=Path, help="write one row per interval to this CSV file")
    b.add_argument("--max-growth", type=float, default=20.0, metavar="MIB_PER_H",
                   help="anonymous memory growth per service, MiB per hour, above which the run fails when the slope "
                        "exceeds it by twice its standard error (default 20)")
    b.add_argument("--min-rate", type=float, default=9.0, metavar="HZ",
                   help="objects rate below which an interval fails the run (default 9)")
    b.set_defaults(func=run_soak, quiet=True)  # the services' logs go to --logs, not the terminal
