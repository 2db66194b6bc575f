"""``cabbage bench detector`` end to end at a tiny size: every pair timed, ratios written."""

import json

from shared.cli import main


def test_bench_detector_times_both_models_on_both_runtimes(tmp_path):
    out = tmp_path / "bench.json"
    rc = main(["bench", "detector", "--imgsz", "128", "--repeats", "7", "--warmup", "1", "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    pairs = res["latency_ms"]
    assert set(pairs) == {f"{m}/{rt}" for m in ("YOLOv8n", "SCEW-YOLOv8") for rt in ("torch", "onnxruntime")}
    assert all(0 < v["median"] <= v["p90"] for v in pairs.values())
    assert set(res["ratio_scew_over_yolov8n"]) == {"torch", "onnxruntime"}
    assert res["models"]["SCEW-YOLOv8"]["params"] == 3_818_755
