"""``cabbage bench detector-service``: frames per second and latency of the real detector service.

Each configuration starts real ``python -m services.detector`` processes, connected by real Zenoh
sessions on 127.0.0.1, and feeds them SyncedFrames carrying one simulator image (full camera
resolution, JPEG) at a rate above what they can detect. Measured over ``seconds`` after a
warm-up, per configuration, in one run so the figures compare side by side:

* fps: Detections received per second (the service's throughput; the rest is skipped by the
  newest-frame rule, and counted);
* latency: frame stamp -> Detections received, p50 / p99 (includes waiting in the latest slot,
  JPEG decode, letterbox, inference, NMS, encode and transport); a configuration ``:full``
  decodes the JPEG at full size (``CABBAGE_JPEG_REDUCE=false``), the others as the service
  does by default (at 1/2, 1/4 or 1/8 of its size where the model's input is no larger);
* inference: the ``inference_ms`` the service reports, p50;
* doubled: frames detected more than once (must be 0; with two instances it checks the split).
"""

from __future__ import annotations

import signal
import subprocess
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared import keys
from shared.bus import ZenohBus
from shared.schemas import Detections, Header, Image, PointCloud, Status, SyncedFrame
from shared.service import wait_for
from shared.testing import free_port, peer_env, peer_settings, spawn

MS = 1_000_000
ROBOT, CAM = "bench", "cam0"


class BenchSetupError(RuntimeError):
    """The benchmark cannot run as asked (weights, export, a service that does not start)."""


@dataclass
class Result:
    """Figures of one configuration."""

    name: str
    instances: int
    detected: int
    seconds: float
    fps: float
    latency_p50: float
    latency_p99: float
    infer_p50: float
    doubled: int
    per_instance: dict[str, int]


def sim_image(seed: int = 0) -> Image:
    """One simulator frame at the camera's full resolution, as the camera service would send it."""
    from services.sim.sim import FieldSim

    sim = FieldSim()
    fr = sim.render(3.0)
    return Image.from_bgr(fr.bgr, Header(stamp_ns=0, frame_id="camera"), quality=90)


def prepare_weights(work: Path, imgsz: int, weights: str | None) -> tuple[Path, Path, str]:
    """A checkpoint and its ONNX export at ``imgsz``: the shipped SCEW-YOLOv8, else an untrained one.

    Speed does not depend on the values of the weights, only on the architecture and input size.
    """
    import torch

    from services.detector.export import export_onnx
    from services.detector.model.yolo import build_model, scew_config
    from services.detector.service import DEFAULT_WEIGHTS
    from services.detector.train import CheckpointError, load_checkpoint, save_checkpoint

    src = Path(weights) if weights else DEFAULT_WEIGHTS["torch"]
    if src.is_file():
        try:
            model, _ = load_checkpoint(src)
        except CheckpointError as exc:
            raise BenchSetupError(str(exc)) from exc
        what = f"{src.name}"
    else:
        if weights:
            raise BenchSetupError(f"{src}: no such file")
        torch.manual_seed(0)
        model = build_model(scew_config(1, ("cabbage",)))
        what = "untrained SCEW-YOLOv8 (shipped weights absent; speed only)"
    pt = work / "bench.pt"
    save_checkpoint(pt, model, train_config={"imgsz": imgsz})
    onnx = export_onnx(model, work / "bench.onnx", imgsz=imgsz)
    return pt, onnx, what


def run_config(name: str, backend: str, weights: Path, instances: int, imgsz: int, threads: int,
               image: Image, rate: float, seconds: float, warmup: float, log_dir: Path,
               jpeg_reduce: bool = True) -> Result:
    """Start ``instances`` detector processes and stream frames at them; returns the figures."""
    ports = [free_port() for _ in range(instances + 1)]
    got: list[tuple[int, Detections]] = []
    lock = threading.Lock()
    procs = []
    env_common = {"CABBAGE_ROBOT": ROBOT, "CABBAGE_CAM": CAM, "CABBAGE_BACKEND": backend,
                  "CABBAGE_WEIGHTS": str(weights), "CABBAGE_IMGSZ": str(imgsz), "CABBAGE_THREADS": str(threads),
                  "CABBAGE_STATUS_PERIOD_S": "5", "CABBAGE_JOIN_GRACE_MS": "300",
                  "CABBAGE_JPEG_REDUCE": str(jpeg_reduce).lower()}
    with ZenohBus.open(peer_settings(listen_port=ports[0])) as bus:

        def on_det(d: Detections) -> None:
            with lock:
                got.append((time.time_ns(), d))

        bus.subscribe(keys.detections(ROBOT, CAM), Detections, on_det, mode="fifo", depth=1024)
        pub = bus.publisher(keys.frame(ROBOT, CAM), SyncedFrame)
        try:
            for i in range(instances):
                env = peer_env(ports[i + 1], tuple(ports[: i + 1]), CABBAGE_INSTANCE=f"b{i}", **env_common)
                procs.append(spawn(["-m", "services.detector"], env, log_dir / f"{name}-b{i}.log"))
            def ready(i: int) -> bool:  # the status carries the model id once the model is loaded
                return any("model_id" in st.info for _, st in bus.get(keys.status(ROBOT, "detector", f"b{i}"),
                                                                       Status, timeout=0.5))

            for i in range(instances):
                if not wait_for(lambda i=i: ready(i), 90, step=0.2):
                    raise BenchSetupError(f"detector b{i} did not start: see {log_dir / f'{name}-b{i}.log'}")
            fid, t_start = 0, time.monotonic()
            t_measure, t_end = t_start + warmup, t_start + warmup + seconds
            first_fid = None
            while time.monotonic() < t_end:
                now = time.time_ns()
                if first_fid is None and time.monotonic() >= t_measure:
                    first_fid = fid
                img = image.model_copy(update={"header": Header(stamp_ns=now, frame_id="camera", seq=fid)})
                pub.put(SyncedFrame(header=Header(stamp_ns=now, frame_id="camera", seq=fid, sync_id=fid), image=img,
                                    cloud=PointCloud.empty(Header(stamp_ns=now, frame_id="livox")), interval_ns=0))
                fid += 1
                time.sleep(max(0.0, t_start + fid / rate - time.monotonic()))
            last_fid = fid
            time.sleep(1.0)
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:  # a stuck process is killed; the figures still count
                    p.kill()
    with lock:
        window = [(t, d) for t, d in got if first_fid <= d.header.sync_id < last_fid]
    counts = Counter(d.header.sync_id for _, d in window)
    lat = np.array([(t - d.image_stamp_ns) / MS for t, d in window]) if window else np.array([np.nan])
    inf = np.array([d.inference_ms for _, d in window]) if window else np.array([np.nan])
    span = (last_fid - first_fid) / rate
    return Result(name, instances, len(counts), span, len(counts) / span, float(np.percentile(lat, 50)),
                  float(np.percentile(lat, 99)), float(np.median(inf)), sum(c > 1 for c in counts.values()),
                  dict(Counter(d.instance for _, d in window)))


def run_bench(args) -> int:
    """Entry point of ``cabbage bench detector-service``."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=150)
    configs = []
    for item in args.configs.split(","):
        backend, _, rest = item.partition(":")
        n, _, decode = rest.partition(":")
        if backend not in ("onnx", "torch") or not n.isdigit() or int(n) < 1 or decode not in ("", "full"):
            raise SystemExit(f"--configs {item!r}: expected BACKEND:INSTANCES[:full], BACKEND onnx or torch "
                             f"(full: decode the JPEG at full size, CABBAGE_JPEG_REDUCE=false)")
        configs.append((backend, int(n), decode != "full"))
    image = sim_image()
    with tempfile.TemporaryDirectory(prefix="bench-detsvc-") as tmp:
        work = Path(tmp)
        try:
            pt, onnx, what = prepare_weights(work, args.imgsz, args.weights)
        except BenchSetupError as exc:
            raise SystemExit(f"bench detector-service: {exc}") from exc
        log_dir = Path(args.log_dir) if args.log_dir else work
        log_dir.mkdir(parents=True, exist_ok=True)
        console.print(f"weights: {what}; input {args.imgsz}; image {image.width}x{image.height} JPEG "
                      f"{len(image.data) // 1024} KB; {args.rate:.0f} frames/s offered for {args.seconds:.0f} s "
                      f"after {args.warmup:.0f} s warm-up; {args.threads} thread(s) per instance")
        results = []
        for backend, n, reduce in configs:
            name = f"{backend}x{n}" + ("" if reduce else " full decode")
            console.print(f"running {name} ...")
            try:
                results.append(run_config(name, backend, onnx if backend == "onnx" else pt, n, args.imgsz,
                                          args.threads, image, args.rate, args.seconds, args.warmup, log_dir,
                                          jpeg_reduce=reduce))
            except BenchSetupError as exc:
                raise SystemExit(f"bench detector-service: {exc}") from exc
    table = Table(title=f"detector service at {args.imgsz} (medians and percentiles over the run)")
    for col in ("config", "fps", "latency p50 ms", "latency p99 ms", "inference p50 ms", "doubled",
                "frames per instance", "fps vs first"):
        table.add_column(col, justify="right")
    base = results[0].fps if results and results[0].fps else float("nan")
    for r in results:
        table.add_row(r.name, f"{r.fps:.2f}", f"{r.latency_p50:.1f}", f"{r.latency_p99:.1f}", f"{r.infer_p50:.1f}",
                      str(r.doubled), " ".join(f"{k}:{v}" for k, v in sorted(r.per_instance.items())),
                      f"{r.fps / base:.2f}x")
    console.print(table)
    return 0
