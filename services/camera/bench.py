"""``cabbage bench camera``: encode cost and capture-to-publish latency for 1624 x 1240 frames.

Frames are real field images (``../shared/data/sugarbeet-weed``, resized to the paper camera's
1624 x 1240) when that folder is there, else a synthetic textured frame; JPEG cost depends on
content, so the source is printed with the figures.

1. Encode: ``make_image`` (what the service runs per frame: encode + message) for JPEG at several
   qualities and for raw bgr8, side by side, median over repeats; the payload size of each.
2. Latency: a real ``python -m services.camera`` process replays a folder of such frames at 10 fps
   over real Zenoh (peer, loopback); this process subscribes and records receive time minus the
   capture stamp, and reads the service's own ``capture_to_publish`` and ``encode`` windows from its
   status queryable. JPEG and raw runs are done one after the other in the same invocation.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from shared import keys
from shared.schemas import Image, Status

W, H = 1624, 1240
FIELD_IMAGES = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "sugarbeet-weed" / "train" / "image"
ROBOT = "benchcam"


def sample_frames(count: int = 4) -> tuple[list[np.ndarray], str]:
    """``count`` 1624x1240 BGR frames and a description of where they came from."""
    import cv2

    files = sorted(FIELD_IMAGES.glob("*.png"))[:count] if FIELD_IMAGES.is_dir() else []
    read = [cv2.imread(str(p)) for p in files]  # a file that does not decode is left out
    frames = [cv2.resize(f, (W, H), interpolation=cv2.INTER_CUBIC) for f in read if f is not None]
    if frames:
        return frames, f"field images ({FIELD_IMAGES}, resized)"
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (0, 0), 3)
    return [np.roll(base, 37 * i, axis=1) for i in range(count)], "synthetic blurred noise"


def encode_figures(frames: list[np.ndarray], repeat: int = 15) -> list[dict]:
    """Median ms and payload size of ``make_image`` per encoding."""
    from services.camera.service import CameraSettings, make_image
    from services.camera.sources import Frame

    rows = []
    for enc, q in (("jpeg", 75), ("jpeg", 90), ("jpeg", 95), ("bgr8", 0)):
        st = CameraSettings(encoding=enc, jpeg_quality=q or 90)
        times, sizes = [], []
        for i in range(repeat):
            f = Frame(frames[i % len(frames)], 0, i)
            t0 = time.perf_counter()
            msg = make_image(f, i, st)
            times.append((time.perf_counter() - t0) * 1e3)
            sizes.append(len(msg.data))
        rows.append({"encoding": enc if enc != "jpeg" else f"jpeg q{q}", "ms": statistics.median(times),
                     "kb": statistics.median(sizes) / 1024})
    return rows


def latency_run(folder: Path, encoding: str, seconds: float, fps: float) -> dict:
    """One camera process over real Zenoh; returns receive-minus-capture and the service's windows."""
    from shared.bus import ZenohBus
    from shared.service import wait_for
    from shared.testing import free_port, peer_env, peer_settings, spawn

    port = free_port()
    env = peer_env(listen_port=port, CABBAGE_ROBOT=ROBOT, CABBAGE_CAM="bench", CABBAGE_SOURCE=f"folder:{folder}",
                   CABBAGE_REPLAY_FPS=str(fps), CABBAGE_LOOP="true", CABBAGE_ENCODING=encoding,
                   CABBAGE_LOG_LEVEL="WARNING")
    proc = spawn(["-m", "services.camera"], env)
    lat: list[float] = []
    try:
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as bus:
            def on(msg: Image) -> None:
                lat.append((time.time_ns() - msg.header.stamp_ns) / 1e6)

            bus.subscribe(keys.image(ROBOT, "bench"), Image, on, mode="fifo", depth=256)
            if not wait_for(lambda: len(lat) > 0, 20):
                raise RuntimeError("camera process published nothing")
            lat.clear()  # drop the start-up frames
            time.sleep(seconds)
            status = bus.get(keys.status(ROBOT, "camera", "0"), Status, timeout=3.0)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    st = status[0][1] if status else None
    got = np.asarray(lat)
    return {
        "encoding": encoding, "received": len(got),
        "recv_p50_ms": float(np.percentile(got, 50)) if len(got) else float("nan"),
        "recv_p99_ms": float(np.percentile(got, 99)) if len(got) else float("nan"),
        "c2p_p50_ms": st.latency_ms.get("capture_to_publish", {}).get("p50", float("nan")) if st else float("nan"),
        "encode_p50_ms": st.latency_ms.get("encode", {}).get("p50", float("nan")) if st else float("nan"),
        "dropped": st.counters.get("frames.dropped", 0) if st else -1,
        "late": st.counters.get("frames.late", 0) if st else -1,
        "behind": st.counters.get("frames.behind_schedule", 0) if st else -1,
    }


def run_bench(args) -> int:
    """Entry point of ``cabbage bench camera``."""
    import cv2

    frames, origin = sample_frames()
    print(f"camera bench, {W}x{H} frames from {origin}")
    rows = encode_figures(frames, args.repeat)
    raw = next(r for r in rows if r["encoding"] == "bgr8")["ms"]
    print(f"{'encoding':<10}{'ms':>8}{'KiB':>9}{'x raw':>8}")
    for r in rows:
        print(f"{r['encoding']:<10}{r['ms']:>8.2f}{r['kb']:>9.0f}{r['ms'] / raw:>8.1f}")
    if args.seconds <= 0:
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        for i, f in enumerate(frames):
            cv2.imwrite(str(Path(tmp) / f"{i:03d}.png"), f)
        runs = [latency_run(Path(tmp), enc, args.seconds, args.fps) for enc in ("jpeg", "bgr8")]
    print(f"\nreal process over Zenoh, {args.fps:g} fps for {args.seconds:g} s each "
          "(capture stamp -> received here; service's own capture->publish and encode)")
    print(f"{'encoding':<9}{'frames':>7}{'recv p50':>10}{'recv p99':>10}{'c2p p50':>9}{'enc p50':>9}{'drop':>6}{'late':>6}{'behind':>8}")
    for r in runs:
        print(f"{r['encoding']:<9}{r['received']:>7}{r['recv_p50_ms']:>10.2f}{r['recv_p99_ms']:>10.2f}"
              f"{r['c2p_p50_ms']:>9.2f}{r['encode_p50_ms']:>9.2f}{r['dropped']:>6}{r['late']:>6}{r['behind']:>8}")
    return 0
