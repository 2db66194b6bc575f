"""SignalWatch: a stop on SIGTERM/SIGINT that never deadlocks and is not held up by native code."""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from shared.signals import SignalWatch

REPO = Path(__file__).resolve().parents[2]

# The main thread spins through Event.wait with a tiny timeout, so it holds the Event's lock as
# often as it can: a handler that called set() itself hung there now and then (with a 0.2 s wait,
# as the service runner's, 32 of 1,500 double signals).
_SPIN = r"""
import sys, threading, time
from shared.signals import SignalWatch
stop = threading.Event()
with SignalWatch.stopping(stop):
    print("ready", flush=True)
    while not stop.wait(0.0005):
        pass
    time.sleep(0.05)  # the service's own stop (workers, bus) takes this long and more
    print("stopped", flush=True)
"""


def _spawn(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)


def test_two_sigterms_back_to_back_always_stop_the_process():
    """As a process that cabbage up restarted gets them at its stop (the launcher's and the kernel's
    parent-death signal): 64 processes, 8 at a time, spaced 0-0.8 ms apart; each exits cleanly."""
    hung, bad = 0, []
    for batch in range(8):
        procs = [_spawn(_SPIN) for _ in range(8)]
        for p in procs:
            assert p.stdout.readline().strip() == "ready"
        for i, p in enumerate(procs):
            p.send_signal(signal.SIGTERM)
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < ((batch * 8 + i) % 40) * 2e-5:
                pass
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                out, _ = p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                hung += 1
                p.kill()
                p.communicate()
                continue
            if p.returncode != 0 or "stopped" not in out:
                bad.append((p.returncode, out))
    assert hung == 0 and not bad, (hung, bad)


def test_a_signal_while_the_main_thread_holds_the_events_lock_still_stops():
    """The deadlock itself, made certain: the signal's handler runs while the main thread holds the
    lock inside the Event (as Event.wait does while it re-takes it after a timeout). A handler that
    called set() would wait on that lock forever; the watch's thread sets it once it is free."""
    code = r"""
import signal, threading
from shared.signals import SignalWatch
stop = threading.Event()
with SignalWatch.stopping(stop):
    with stop._cond:  # Event's own lock, held as its wait() holds it
        signal.raise_signal(signal.SIGTERM)  # the Python-level handler runs here, in this thread
        for _ in range(1000):
            pass
    print("set" if stop.wait(5) else "not set", flush=True)
"""
    p = _spawn(code)
    try:
        out, _ = p.communicate(timeout=15)
    finally:
        p.kill()
    assert p.returncode == 0 and out.strip() == "set", (p.returncode, out)


def test_the_stop_comes_while_the_main_thread_is_busy_in_native_code():
    """A Python handler waits until the main thread is back in the interpreter; the watch's thread
    sets the stop at once (so a service blocked in a Zenoh open or a socket call still hears it)."""
    code = r"""
import hashlib, sys, threading, time
from shared.signals import SignalWatch
stop = threading.Event()
def said(signum):
    print(f"signal {signum} at {time.monotonic():.6f}", flush=True)
with SignalWatch.stopping(stop, log=said):
    print("busy", flush=True)
    hashlib.pbkdf2_hmac("sha256", b"x", b"salt", 4_000_000)  # one C call of a second or more
    print(f"done at {time.monotonic():.6f} stop={stop.is_set()}", flush=True)
"""
    p = _spawn(code)
    assert p.stdout.readline().strip() == "busy"
    time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=60)
    lines = out.splitlines()
    assert lines[0].startswith(f"signal {int(signal.SIGTERM)} at ") and lines[1].startswith("done at "), out
    heard, done = float(lines[0].split()[-1]), float(lines[1].split()[2])
    assert heard < done and lines[1].endswith("stop=True"), out


def test_leaving_the_watch_puts_the_handlers_and_the_wakeup_fd_back():
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    fd = signal.set_wakeup_fd(-1)
    signal.set_wakeup_fd(fd)
    stop = threading.Event()
    with SignalWatch.stopping(stop, [signal.SIGINT]) as w:
        assert signal.getsignal(signal.SIGINT) is not before[signal.SIGINT]
        assert signal.getsignal(signal.SIGTERM) is before[signal.SIGTERM]  # only what it was given
        signal.raise_signal(signal.SIGINT)
        assert stop.wait(2.0)
        reader = w._thread
    assert {s: signal.getsignal(s) for s in before} == before
    assert signal.set_wakeup_fd(fd) == fd
    assert not reader.is_alive()


def test_a_failing_callback_does_not_deafen_the_watch(caplog):
    calls = []

    def callback(signum):
        calls.append(signum)
        if len(calls) == 1:
            raise RuntimeError("boom")

    with SignalWatch(callback, [signal.SIGUSR1]):
        signal.raise_signal(signal.SIGUSR1)
        deadline = time.monotonic() + 2
        while not calls and time.monotonic() < deadline:
            time.sleep(0.01)
        signal.raise_signal(signal.SIGUSR1)
        while len(calls) < 2 and time.monotonic() < deadline + 2:
            time.sleep(0.01)
    assert calls == [signal.SIGUSR1, signal.SIGUSR1]
    assert "the callback failed" in caplog.text and "boom" in caplog.text


def test_only_the_main_thread_can_watch():
    err = []

    def other():
        try:
            with SignalWatch.stopping(threading.Event()):
                pass
        except ValueError as exc:
            err.append(str(exc))

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert err and "main thread" in err[0]
