"""Shared memory and the lock limit: a process that cannot lock Zenoh's segments must not lose messages.

Zenoh locks every shared-memory segment it makes or maps in RAM (mlock). A process without
CAP_IPC_LOCK whose RLIMIT_MEMLOCK is Linux's usual 8 MiB cannot map a 16 MiB segment of a
publisher that can: with shared memory on it negotiates it with that publisher anyway and then drops
each message carried in it (1 of 30 images arrived, eclipse-zenoh 1.10.2, 2026-12-24). Such a
process is a service run by an ordinary user beside a stack whose containers have IPC_LOCK, or a
container without it. The bus turns shared memory off for itself there, so the payloads are copied
to it instead.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from shared import keys, shm
from shared.bus import ZenohBus, zenoh_config
from shared.schemas import Header, Image
from shared.settings import ServiceSettings
from shared.testing import REPO, free_port, peer_env, peer_settings

# Counts the images it receives; done 2 s after the last one (or after 20 s).
SUBSCRIBER = textwrap.dedent("""
    import json, time
    from shared import keys
    from shared.bus import ZenohBus
    from shared.schemas import Image
    from shared.settings import ServiceSettings
    got = []
    with ZenohBus.open(ServiceSettings()) as bus:   # CABBAGE_ZENOH_SHM unset: the default, on
        bus.subscribe(keys.image("r1", "cam0"), Image, got.append, mode="fifo")
        time.sleep(1.0)
        print("ready", flush=True)
        last, quiet, t0 = 0, 0.0, time.monotonic()
        while time.monotonic() - t0 < 20 and not (got and quiet >= 2.0):
            time.sleep(0.25)
            quiet = quiet + 0.25 if len(got) == last else 0.0
            last = len(got)
    print(json.dumps({"received": len(got)}), flush=True)
""")


def publish_images(bus: ZenohBus, n: int = 30) -> None:
    """``n`` raw frames of the sim profile's size (406 x 310 BGR, 0.4 MB) at 10 Hz."""
    bgr = np.random.default_rng(3).integers(0, 256, (310, 406, 3), np.uint8)
    pub = bus.publisher(keys.image("r1", "cam0"), Image, qos="block")
    for i in range(n):
        pub.put(Image.from_bgr(bgr, Header(stamp_ns=time.time_ns(), frame_id="cam0", seq=i), encoding="bgr8"))
        time.sleep(0.1)


# Run as root, setpriv takes CAP_IPC_LOCK out of the child's bounding set, so it keeps no way to
# lock past its RLIMIT_MEMLOCK, as an ordinary user's process.
NO_LOCK = ["setpriv", "--bounding-set", "-ipc_lock", "--inh-caps", "-ipc_lock"]


def _can_lock_segments_here() -> bool:
    return shm.lock_capacity().ok


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux capabilities and rlimits")
def test_a_process_that_cannot_lock_still_receives_every_image_a_locking_one_sends():
    if shutil.which("setpriv") is None:
        pytest.skip("setpriv (util-linux) is not installed: no way to start a process without CAP_IPC_LOCK")
    if not _can_lock_segments_here():
        pytest.skip("this process cannot lock Zenoh's segments either, so none of its messages go through "
                    f"shared memory ({shm.lock_capacity().reason})")
    probe = subprocess.run([*NO_LOCK, sys.executable, "-c",
                            "from shared import shm; c = shm.lock_capacity(); print(int(c.ok))"],
                           cwd=REPO, env=peer_env(), capture_output=True, text=True, check=False)
    if probe.returncode != 0:
        pytest.skip(f"setpriv cannot drop CAP_IPC_LOCK here (not root?): {probe.stderr.strip()}")
    if probe.stdout.strip() != "0":
        pytest.skip("a process without CAP_IPC_LOCK may still lock enough here (RLIMIT_MEMLOCK is high)")

    port = free_port()
    with ZenohBus.open(peer_settings(port)) as bus:
        sub = subprocess.Popen([*NO_LOCK, sys.executable, "-c", SUBSCRIBER], cwd=REPO,
                               env=peer_env(connect_ports=(port,)), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        try:
            assert sub.stdout.readline().strip() == "ready", sub.stderr.read()
            publish_images(bus)
            out, err = sub.communicate(timeout=30)
        finally:
            if sub.poll() is None:
                sub.kill()
                sub.wait()
    received = json.loads(out.strip().splitlines()[-1])["received"]
    assert received >= 29, f"the process that cannot lock received {received} of 30 images\n{err[-2000:]}"
    assert "shared memory off" in err, err[-2000:]


def test_lock_capacity_reads_the_capability_and_the_limit():
    mib = 1024 * 1024
    no_cap = "Name:\tpython\nCapEff:\t00000000a80425fb\n"   # Docker's default set: no IPC_LOCK (bit 14)
    with_cap = "Name:\tpython\nCapEff:\t00000000a80465fb\n"  # the same with IPC_LOCK
    assert not shm.lock_capacity(no_cap, 8 * mib).ok
    why = shm.lock_capacity(no_cap, 8 * mib).reason
    assert "8 MiB" in why and "CAP_IPC_LOCK" in why and "16 MiB" in why and "losing" in why, why
    assert shm.lock_capacity(with_cap, 8 * mib).ok
    assert shm.lock_capacity(no_cap, shm.RLIM_INFINITY).ok
    assert shm.lock_capacity(no_cap, shm.LOCK_NEEDED_BYTES).ok
    assert not shm.lock_capacity(no_cap, shm.LOCK_NEEDED_BYTES - 1).ok
    assert not shm.lock_capacity("Name:\tpython\n", 64 * 1024).ok  # no CapEff line: no capability assumed
    # In a user namespace of its own (rootless Docker or Podman) the bit is there, but mlock asks the
    # initial namespace: the limit decides.
    rootless = shm.lock_capacity(with_cap, 8 * mib, uid_map="         0       1000          1\n  1 100000 65536\n")
    assert not rootless.ok and "only in a user namespace of its own" in rootless.reason, rootless
    assert shm.initial_user_namespace("         0          0 4294967295\n")
    assert shm.lock_capacity(with_cap, shm.RLIM_INFINITY, uid_map="0 1000 1").ok


def test_the_session_config_turns_shared_memory_off_where_it_cannot_lock(monkeypatch, caplog, tmp_path):
    cannot = shm.LockCapacity(False, "this process may lock 8 MiB (RLIMIT_MEMLOCK) and has no CAP_IPC_LOCK")
    monkeypatch.setattr(shm, "lock_capacity", lambda *a, **k: cannot)
    monkeypatch.setattr(shm, "_warned", False)
    monkeypatch.setattr(shm, "state", None)  # put back after: other tests' services say nothing of it
    conf = zenoh_config(ServiceSettings(zenoh_shm=True))
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    assert any("shared memory off" in r.getMessage() and "8 MiB" in r.getMessage() for r in caplog.records)
    assert shm.state == "off: this process may lock 8 MiB (RLIMIT_MEMLOCK) and has no CAP_IPC_LOCK", shm.state
    # A Zenoh config file that turns it on gets the same.
    f = tmp_path / "client.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] }, '
                 'transport: { shared_memory: { enabled: true } } }')
    conf = zenoh_config(ServiceSettings(zenoh_config=str(f)))
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    # Where it can lock, the setting stands either way.
    monkeypatch.setattr(shm, "lock_capacity", lambda *a, **k: shm.LockCapacity(True, ""))
    assert json.loads(zenoh_config(ServiceSettings(zenoh_shm=True)).get_json("transport/shared_memory/enabled")) is True
    assert shm.state == "on"
    assert json.loads(zenoh_config(ServiceSettings(zenoh_shm=False)).get_json("transport/shared_memory/enabled")) is False
    assert shm.state == "off (CABBAGE_ZENOH_SHM turns it off)"


def test_a_service_says_in_its_status_whether_it_shares_memory(monkeypatch):
    from shared.fakebus import FakeBus
    from shared.service import Service

    svc = Service("probe", ServiceSettings(), FakeBus())
    monkeypatch.setattr(shm, "state", None)  # no Zenoh session: nothing to say
    assert "shared_memory" not in svc.status().info
    monkeypatch.setattr(shm, "state", "off: this process may lock 8 MiB")
    assert svc.status().info["shared_memory"] == "off: this process may lock 8 MiB"


def test_the_router_config_gets_the_same(monkeypatch):
    """The router opens its session from the file its CLI writes, through the same function."""
    monkeypatch.setattr(shm, "lock_capacity", lambda *a, **k: shm.LockCapacity(False, "no lock"))
    monkeypatch.setattr(shm, "_warned", False)
    monkeypatch.setattr(shm, "state", None)
    conf = zenoh_config(ServiceSettings(zenoh_config=str(REPO / "deploy/zenoh/router.json5")))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux capabilities and rlimits")
def test_cabbage_status_names_a_service_that_copies_because_it_cannot_lock(tmp_path):
    if shutil.which("setpriv") is None:
        pytest.skip("setpriv (util-linux) is not installed")
    port = free_port()
    env = peer_env(listen_port=port, CABBAGE_ROBOT="probebot", CABBAGE_STATUS_PERIOD_S="0.2")
    with open(tmp_path / "probe.log", "wb") as log:
        proc = subprocess.Popen([*NO_LOCK, sys.executable, "-m", "tests.shared.probe_service"], cwd=REPO, env=env,
                                stdout=log, stderr=subprocess.STDOUT)
    try:
        cli = peer_env(connect_ports=(port,), COLUMNS="200")
        deadline = time.monotonic() + 20
        while True:
            out = subprocess.run([sys.executable, "-m", "shared.cli", "status", "--robot", "probebot", "--json"],
                                 cwd=REPO, env=cli, capture_output=True, text=True, check=False)
            if (out.returncode == 0 and "shared_memory" in out.stdout) or time.monotonic() > deadline \
                    or proc.poll() is not None:
                break
            time.sleep(0.5)
        rows = json.loads(out.stdout) if out.returncode == 0 else []
        assert rows, out.stdout + out.stderr + (tmp_path / "probe.log").read_text()
        state = rows[0]["status"]["info"]["shared_memory"]
        if state == "on":
            pytest.skip("a process without CAP_IPC_LOCK may lock enough here (RLIMIT_MEMLOCK is high)")
        assert state.startswith("off: this process may lock"), state
        table = subprocess.run([sys.executable, "-m", "shared.cli", "status", "--robot", "probebot"], cwd=REPO,
                               env=cli, capture_output=True, text=True, check=False)
        assert "probebot/probe/0 shared memory off: this process may lock" in table.stdout, table.stdout
    finally:
        proc.terminate()
        proc.wait(timeout=5)
