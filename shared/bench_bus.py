"""``cabbage bench bus``: codec cost, and publish-to-receive latency between two processes.

The receiver is a real service process (:func:`receiver_main`) that records, for each message,
host receive time minus the header stamp set just before ``put``; both processes share the host
clock, so that is the one-way latency including encode, transport, queue hand-off and decode. The
figures come back through the receiver's status queryable. Latency runs are done with Zenoh's
shared memory on and off.
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from shared import keys
from shared.codec import decode, encode
from shared.schemas import Header, Image, PointCloud, Status
from shared.service import run_main, wait_for
from shared.settings import ServiceSettings

ROBOT = "benchbot"


def sample_cloud(n: int = 10_000, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud(header=Header(stamp_ns=time.time_ns(), frame_id="livox"), device_stamp_ns=0,
                      xyz=rng.normal(size=(n, 3)).astype(np.float32),
                      reflectivity=rng.integers(0, 256, n).astype(np.uint8), tag=np.zeros(n, np.uint8),
                      t_offset_ns=(np.arange(n) * 10_000).astype(np.uint32))


def sample_image(nbytes: int = 300_000, seed: int = 0) -> Image:
    """An Image carrying ``nbytes`` of JPEG-sized payload (content is not decoded here)."""
    data = np.random.default_rng(seed).integers(0, 256, nbytes, dtype=np.uint8).tobytes()
    return Image(header=Header(stamp_ns=time.time_ns(), frame_id="cam"), encoding="jpeg", width=1624,
                 height=1240, data=data)


def _median_us(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def codec_figures(repeat: int = 200) -> dict[str, float]:
    pc, im = sample_cloud(), sample_image()
    pcb, imb = encode(pc), encode(im)
    return {
        "cloud10k_encode_us": _median_us(lambda: encode(pc), repeat),
        "cloud10k_decode_us": _median_us(lambda: decode(pcb, "k", expect=PointCloud), repeat),
        "image300k_encode_us": _median_us(lambda: encode(im), repeat),
        "image300k_decode_us": _median_us(lambda: decode(imb, "k", expect=Image), repeat),
        "cloud10k_bytes": float(len(pcb)),
        "image300k_bytes": float(len(imb)),
    }


def receiver_main(svc) -> None:
    """Receiver side: observe publish-to-receive latency per stream."""

    def observer(name):
        def on(msg) -> None:
            svc.stats.observe(name, (time.time_ns() - msg.header.stamp_ns) / 1e6)
            svc.stats.inc(f"{name}.n")
        return on

    svc.subscribe(keys.cloud(ROBOT, "bench"), PointCloud, observer("cloud"), mode="fifo", depth=4096)
    svc.subscribe(keys.image(ROBOT, "bench"), Image, observer("image"), mode="fifo", depth=4096)


def latency_run(shm: bool, count: int, rate: float) -> dict[str, dict[str, float]]:
    from shared.bus import ZenohBus
    from shared.testing import free_port, peer_env, peer_settings, spawn

    port = free_port()
    env = peer_env(listen_port=port, CABBAGE_ROBOT=ROBOT, CABBAGE_ZENOH_SHM=str(shm).lower(),
                   CABBAGE_STATUS_PERIOD_S="3600", CABBAGE_LOG_LEVEL="WARNING")
    proc = spawn(["-m", "shared.bench_bus"], env)
    try:
        with ZenohBus.open(peer_settings(connect_ports=(port,), zenoh_shm=shm)) as bus:
            if not wait_for(lambda: bus.alive(keys.all_alive(ROBOT), 0.5), 20):
                raise RuntimeError("bench receiver did not come up")
            results = {}
            for name, key, schema, make in (("cloud", keys.cloud(ROBOT, "bench"), PointCloud, sample_cloud),
                                            ("image", keys.image(ROBOT, "bench"), Image, sample_image)):
                pub = bus.publisher(key, schema, qos="block")
                msg = make()
                time.sleep(0.3)
                for _ in range(20):  # warm-up, also waits for the route
                    msg.header.stamp_ns = time.time_ns()
                    pub.put(msg)
                    time.sleep(1 / rate)
                want = count + 20
                for _ in range(count):
                    msg.header.stamp_ns = time.time_ns()
                    pub.put(msg)
                    time.sleep(1 / rate)

                def received(name: str = name) -> int:
                    st = bus.get(keys.status(ROBOT, "benchrx", "0"), Status, 1.0)
                    return st[0][1].counters.get(f"{name}.n", 0) if st else 0

                wait_for(lambda want=want: received() >= want, 10, 0.2)
                st = bus.get(keys.status(ROBOT, "benchrx", "0"), Status, 1.0)[0][1]
                results[name] = dict(st.latency_ms.get(name, {}), received=st.counters.get(f"{name}.n", 0),
                                     sent=want)
            return results
    finally:
        proc.terminate()
        proc.wait(10)


def run_bench(args) -> int:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print("[bold]codec[/] (median of 200)")
    for k, v in codec_figures().items():
        con.print(f"  {k:<22} {v:12.1f}")
    table = Table(title=f"publish -> receive, two processes over loopback, {args.rate:.0f} msg/s, "
                        f"{args.count} messages (ms)")
    for col in ("payload", "shm", "p50", "p90", "p99", "max", "received/sent"):
        table.add_column(col)
    for shm in (True, False):
        res = latency_run(shm, args.count, args.rate)
        for name, r in res.items():
            table.add_row({"cloud": "10k-point cloud", "image": "300 KB image"}[name], "on" if shm else "off",
                          f"{r.get('p50', float('nan')):.3f}", f"{r.get('p90', float('nan')):.3f}",
                          f"{r.get('p99', float('nan')):.3f}", f"{r.get('max', float('nan')):.3f}",
                          f"{r['received']}/{r['sent']}")
    con.print(table)
    return 0


if __name__ == "__main__":
    sys.exit(run_main("benchrx", ServiceSettings, receiver_main))
