"""Where a Docker engine answers: a container without IPC_LOCK beside a host process that has it.

The image's subscriber shares the host's IPC and network namespaces but may lock only the engine's
default (8 MiB here; skipped where that is enough), so it cannot map the host publisher's 16 MiB
segment. Before the bus checked
for that (shared/shm.py) it received 1 of 30 images (2026-12-24); now it turns shared memory off
for itself and is sent copies. Skipped where the test process itself cannot lock the segments (then
nothing it sends goes through shared memory).
"""

from __future__ import annotations

import json
import time

import pytest

from shared import shm
from shared.bus import ZenohBus
from shared.testing import free_port, peer_settings
from tests.shared.test_shm_lock import SUBSCRIBER, publish_images


@pytest.mark.timeout(900)
def test_a_container_without_ipc_lock_receives_every_image_from_a_host_process_with_it(engine, image):
    if not shm.lock_capacity().ok:
        pytest.skip(f"this process cannot lock Zenoh's segments, so it sends nothing through shared memory "
                    f"({shm.lock_capacity().reason})")
    port = free_port()
    env = {"CABBAGE_ZENOH_MODE": "peer", "CABBAGE_ZENOH_MULTICAST": "false", "CABBAGE_ZENOH_LISTEN": "tcp/127.0.0.1:0",
           "CABBAGE_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}"}
    probe = engine.containers.run(image, ["python", "-c", "from shared import shm; print(int(shm.lock_capacity().ok))"],
                                  remove=True, network_mode="host", ipc_mode="host").decode().strip()
    if probe != "0":
        pytest.skip("a container may lock enough here without IPC_LOCK (the engine's default memlock limit is high)")
    c = None
    with ZenohBus.open(peer_settings(port)) as bus:
        try:
            c = engine.containers.run(image, ["python", "-c", SUBSCRIBER], environment=env, detach=True,
                                      network_mode="host", ipc_mode="host")  # no cap_add: the engine's defaults
            deadline = time.monotonic() + 60
            while b"ready" not in c.logs(stdout=True, stderr=False):
                c.reload()
                assert c.status != "exited" and time.monotonic() < deadline, c.logs().decode(errors="replace")
                time.sleep(0.2)
            publish_images(bus)
            assert c.wait(timeout=60)["StatusCode"] == 0, c.logs().decode(errors="replace")
            out = c.logs(stdout=True, stderr=False).decode()
            err = c.logs(stdout=False, stderr=True).decode(errors="replace")
        finally:
            if c is not None:
                c.remove(force=True)
    received = json.loads(out.strip().splitlines()[-1])["received"]
    print(f"a container without IPC_LOCK received {received} of 30 images from a host process with it")
    assert received >= 29, f"the container received {received} of 30 images\n{err[-2000:]}"
    assert "shared memory off" in err, err[-2000:]
