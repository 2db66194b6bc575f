"""`cabbage bench soak`: its pure parts, and a short run of real services from the repo's compose file."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from services.stack.launcher import REPO
from services.stack.soak import growth_per_hour, loss_counters, memory_mb


def test_growth_per_hour_is_the_slope_after_the_start_up_quarter():
    t = np.arange(0, 3600, 60.0)
    flat_after_start = np.where(t < 600, 100 + t / 10, 160.0)  # start-up fill, then steady
    assert abs(growth_per_hour(t, flat_after_start)) < 1.0
    leak = 200 + 30.0 * t / 3600  # 30 MiB per hour
    assert abs(growth_per_hour(t, leak) - 30.0) < 1e-6
    with_gaps = leak.copy()
    with_gaps[10] = np.nan  # a sample taken while the service restarted
    assert abs(growth_per_hour(t, with_gaps) - 30.0) < 1e-6
    assert np.isnan(growth_per_hour(t[:2], leak[:2]))  # fewer than 3 samples: no slope


def test_loss_counters_pick_what_was_lost_late_or_refused():
    c = {"frames": 10, "frames.late": 2, "join.expired": 1, "rejected.detections": 3, "points": 9,
         "queue.dropped": 4, "window.incomplete": 1, "objects.published": 10}
    assert loss_counters(c) == {"frames.late": 2, "join.expired": 1, "rejected.detections": 3, "queue.dropped": 4,
                                "window.incomplete": 1}


def test_memory_of_a_process_that_holds_64_mib_and_of_none():
    # a fresh process: in this one, freed heap from earlier tests may take a new block unseen
    code = "import numpy as np, sys, time; a = np.ones(64 * 2**20 // 8); print('held', flush=True); time.sleep(30)"
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        rss, anon = memory_mb(p.pid)
    finally:
        p.kill()
        p.wait()
    assert 64 <= anon < rss < 100_000, (rss, anon)
    assert all(np.isnan(memory_mb(2**22 + 12345)))


def _children(pid: int) -> dict[int, str]:
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


def test_a_short_soak_samples_each_service_and_names_a_restart(tmp_path):
    """Router and sync only (no objects flow, so the rate check fails too): every interval has a row
    with each service's memory; sync killed mid-run is restarted and the verdict names it. At 80
    columns the summary keeps each service's name and figures whole, and says why there is no rate."""
    out = tmp_path / "soak.csv"
    cmd = [sys.executable, "-m", "shared.cli", "bench", "soak", "--only", "router,sync-sim", "--free-ports",
           "--duration", "6", "--every", "2", "--warmup", "1", "--csv", str(out)]
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env={**os.environ, "COLUMNS": "80"})
    try:
        deadline = time.monotonic() + 60
        sync = []
        while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 0):
            sync = [pid for pid, c in _children(p.pid).items() if "services.sync" in c]
            time.sleep(0.2)
        assert sync, "sync never started"
        os.kill(sync[0], signal.SIGKILL)
        text, _ = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 1, text
    assert "restarted: sync-sim x1" in text and "did not stop" not in text, text
    assert "rate below 9 Hz in 3 interval(s)" in text, text
    assert "memory growth not judged" in text, text
    assert "0 Hz throughout: no Objects reached the observer" in text and "Warning" not in text, text
    # the summary's rows: a service's name and its memory "first->last" (a folded verdict line may
    # also start with a service's name)
    table = [ln.split() for ln in text.splitlines()
             if ln.strip().startswith(("router ", "sync-sim ")) and "->" in ln.split()[1]]
    assert [r[0] for r in table] == ["router", "sync-sim"] and all("->" in r[1] and "…" not in "".join(r)
                                                                  for r in table), text
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 3, rows
    assert all(float(r["router.rss_mb"]) > float(r["router.anon_mb"]) > 5 for r in rows), rows
    assert rows[-1]["sync-sim.restarts"] == "1", rows


def test_a_leak_is_a_slope_beyond_its_error_not_the_swings_of_a_short_run():
    """Fusion's anonymous memory in a real 15 min soak (CSV of 2026-12-23): it swings by 7 MiB with
    the scene and its slope came out at +20.7 MiB/h, first to last 139 -> 140 MiB. The error of that
    slope is larger than the slope; a steady 30 MiB/h leak under the same swings stands out."""
    from services.stack.soak import growth_fit

    t = np.arange(60.0, 960.0, 60.0)
    swings = np.array([138.8, 143.6, 138.1, 138.0, 139.1, 144.5, 142.3, 144.6, 139.4, 145.2, 147.1, 146.9,
                       142.5, 144.8, 140.2])
    slope, se = growth_fit(t, swings)
    assert slope > 20 and slope - 2 * se < 20  # not judged a leak against the default 20 MiB/h
    hour = np.arange(60.0, 3660.0, 60.0)
    swing_hour = np.resize(swings - swings.mean(), hour.size)
    slope, se = growth_fit(hour, 140 + 30.0 * hour / 3600 + swing_hour)
    assert abs(slope - 30) < 5 and slope - 2 * se > 20  # a leak beyond the noise is caught
    assert np.all(np.isnan(growth_fit(t[:2], swings[:2])))
