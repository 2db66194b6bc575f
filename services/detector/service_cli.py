"""``cabbage bench detector-service``: the detector service's fps and latency (see service_bench.py)."""

from __future__ import annotations

import argparse


def _cmd_bench(args: argparse.Namespace) -> int:
    from services.detector.service_bench import run_bench

    return run_bench(args)


def register_bench(bench_sub: argparse._SubParsersAction) -> None:
    """Add ``cabbage bench detector-service``."""
    p = bench_sub.add_parser("detector-service",
                             help="fps and latency of python -m services.detector per backend and with two instances")
    p.add_argument("--imgsz", type=int, default=640,
                   help="model input size the weights are exported at (default 640, the paper's; the stack runs "
                        "the shipped model at its own 320: --imgsz 320 for those figures)")
    p.add_argument("--configs", default="onnx:1,torch:1,onnx:2",
                   help="BACKEND:INSTANCES[:full] list, run one after the other; :full decodes the JPEG at "
                        "full size instead of reduced (default onnx:1,torch:1,onnx:2)")
    p.add_argument("--threads", type=int, default=1, help="inference threads per instance (default 1)")
    p.add_argument("--rate", type=float, default=30.0, help="frames per second offered (default 30)")
    p.add_argument("--seconds", type=float, default=15.0, help="measured seconds per configuration (default 15)")
    p.add_argument("--warmup", type=float, default=4.0, help="seconds before measuring (default 4)")
    p.add_argument("--weights", default=None, help="checkpoint to time (default: the shipped SCEW-YOLOv8)")
    p.add_argument("--log-dir", default=None, help="keep the services' logs here")
    p.set_defaults(func=_cmd_bench)
