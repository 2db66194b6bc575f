"""``cabbage bench router``: what the farm's secure link costs, and how fast the farm files objects.

One run, side by side, through one real router process (deploy/zenoh/router.json5 with throwaway
certificates from deploy/make-certs.sh):

- robot client -> router -> robot client over plain TCP (what the services do), and
- robot client -> router -> farm over TLS with mutual authentication and access control,

both subscribed to the same stream of ``Objects`` (20 objects each, ~2 KB) at ``--rate`` messages/s;
one-way latency is receive time minus the publisher's stamp, all on one host clock. Then the farm's
SQLite store: median time to file one such message in a WAL file. And what one container
healthcheck costs (``python -m shared.healthcheck``: a process, the imports, one session).
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from shared import keys
from shared.schemas import Header, Object3D, Objects
from shared.testing import REPO, free_port


def _objects(seq: int, n: int = 20) -> Objects:
    objs = [Object3D(detection=i, class_id=0, class_name="cabbage", score=0.9, box=(1.0, 2.0, 3.0, 4.0),
                     position_lidar=(2.0, 0.1 * i, -0.7), position_cam=(0.1 * i, 0.7, 2.0), range_m=2.1,
                     sigma_m=0.004, n_points=40) for i in range(n)]
    return Objects(header=Header(stamp_ns=time.time_ns(), frame_id="camera", seq=seq), detections_stamp_ns=0,
                   n_detections=n, objects=objs)


def _client(endpoint: str, tls: dict | None = None):
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def _wait_port(port: int, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    import socket

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"router exited with {proc.returncode}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"router not listening on {port} after {timeout} s")


def _pct(ms: list[float]) -> str:
    if not ms:
        return "nothing received"
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return f"p50 {p50:.3f} / p90 {p90:.3f} / p99 {p99:.3f} ms (n={len(ms)})"


@contextmanager
def bench_router():
    """A router process on deploy/zenoh/router.json5 with throwaway certificates: yields (tcp, tls, certs)."""
    with tempfile.TemporaryDirectory(prefix="cabbage-bench-router-") as tmp:
        certs = Path(tmp) / "certs"
        subprocess.run(["bash", str(REPO / "deploy" / "make-certs.sh"), str(certs)], check=True, capture_output=True)
        tcp, tls = free_port(), free_port()
        env = {**os.environ, "PYTHONPATH": str(REPO), "CABBAGE_TLS_DIR": str(certs), "CABBAGE_ROBOT": "bench",
               "CABBAGE_ZENOH_LISTEN": f"tcp/127.0.0.1:{tcp},tls/127.0.0.1:{tls}"}
        router = subprocess.Popen([sys.executable, "-m", "services.router", "--config",
                                   str(REPO / "deploy" / "zenoh" / "router.json5")], cwd=REPO, env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            _wait_port(tcp, router)
            _wait_port(tls, router)
            yield tcp, tls, certs
        finally:
            router.terminate()
            router.wait(timeout=5)


def bench_link(tcp: int, tls: int, certs: Path, count: int, rate: float) -> dict[str, list[float]]:
    """One-way latencies (ms) of the same Objects stream to a TCP robot client and to the TLS farm."""
    import zenoh

    from shared.codec import decode, encode, encoding_of

    lat: dict[str, list[float]] = {"tcp": [], "tls": []}
    lock = threading.Lock()
    farm_tls = {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
                "connect_certificate": str(certs / "farm.pem"), "connect_private_key": str(certs / "farm.key")}
    with _client(f"tcp/127.0.0.1:{tcp}") as pub_s, _client(f"tcp/127.0.0.1:{tcp}") as tcp_s, \
            _client(f"tls/127.0.0.1:{tls}", farm_tls) as tls_s:

        def sink(name):
            def on(sample):
                now = time.time_ns()
                msg = decode(sample.payload.to_bytes(), str(sample.key_expr), None, Objects)
                with lock:
                    lat[name].append((now - msg.header.stamp_ns) / 1e6)
            return on

        subs = [tcp_s.declare_subscriber(keys.all_objects(), sink("tcp")),
                tls_s.declare_subscriber(keys.all_objects(), sink("tls"))]
        pub = pub_s.declare_publisher(keys.objects("bench", "cam0"), encoding=zenoh.Encoding(encoding_of(_objects(0))),
                                      congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        time.sleep(1.0)  # declarations propagate through the router
        period = 1.0 / rate
        t0 = time.perf_counter()
        for seq in range(count):
            pub.put(encode(_objects(seq)))
            delay = t0 + (seq + 1) * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        time.sleep(0.5)
        for s in subs:
            s.undeclare()
        pub.undeclare()
    return lat


def bench_healthcheck(tcp: int, repeat: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds of one ``python -m shared.healthcheck router`` against the router."""
    walls, cpus = [], []
    env = {**os.environ, "PYTHONPATH": str(REPO), "CABBAGE_ROBOT": "bench"}
    for _ in range(repeat):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        out = subprocess.run([sys.executable, "-m", "shared.healthcheck", "router", "--connect",
                              f"tcp/127.0.0.1:{tcp}"], cwd=REPO, env=env, capture_output=True, text=True, check=False)
        walls.append(time.perf_counter() - t)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
        if out.returncode != 0:
            raise RuntimeError(f"healthcheck failed: {out.stdout}{out.stderr}")
    return statistics.median(walls), statistics.median(cpus)


def bench_store(repeat: int, synchronous: str = "NORMAL") -> float:
    """Median milliseconds to file one 20-object message in a WAL SQLite file."""
    from services.farm.store import ObjectStore

    key = keys.objects("bench", "cam0")
    with tempfile.TemporaryDirectory() as tmp, ObjectStore(Path(tmp) / "farm.sqlite", synchronous) as st:
        times = []
        for seq in range(repeat):
            msg = _objects(seq)
            t = time.perf_counter()
            st.add(key, msg)
            times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def run_bench(args) -> int:
    from rich.console import Console

    con = Console()
    with bench_router() as (tcp, tls, certs):
        lat = bench_link(tcp, tls, certs, args.count, args.rate)
        wall, cpu = bench_healthcheck(tcp, args.health_repeat)
    con.print(f"[bold]robot -> router -> client, {args.count} Objects (20 objects) at {args.rate:g}/s[/bold]")
    con.print(f"  tcp, robot service: {_pct(lat['tcp'])}")
    con.print(f"  mTLS + ACL, farm  : {_pct(lat['tls'])}")
    if lat["tcp"] and lat["tls"]:
        ratio = np.median(lat["tls"]) / np.median(lat["tcp"])
        con.print(f"  median ratio tls/tcp: {ratio:.2f}; lost: tcp {args.count - len(lat['tcp'])}, "
                  f"tls {args.count - len(lat['tls'])}")
    con.print(f"[bold]healthcheck[/bold] (python -m shared.healthcheck router, median of {args.health_repeat}):")
    con.print(f"  wall {wall * 1e3:.0f} ms, CPU {cpu * 1e3:.0f} ms")
    ms = bench_store(args.store_repeat)
    full = bench_store(args.store_repeat, "FULL")
    con.print(f"[bold]farm store[/bold], WAL, median of {args.store_repeat} 20-object messages:")
    con.print(f"  synchronous=NORMAL (ours): {ms:.3f} ms per message ({1000 / ms:.0f} messages/s)")
    con.print(f"  synchronous=FULL         : {full:.3f} ms per message (x{full / ms:.1f})")
    return 0
