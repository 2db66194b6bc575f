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


def test_json_alone_prints_the_results_on_stdout_and_the_tables_on_stderr():
    import subprocess
    import sys

    from shared.testing import REPO

    out = subprocess.run([sys.executable, "-m", "shared.cli", "bench", "detector", "--flops-only", "--imgsz", "128",
                          "--json"], cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)  # nothing else on stdout
    assert res["imgsz"] == 128 and res["models"]["SCEW-YOLOv8"]["params"] == 3_818_755
    assert "GFLOPs at 128" in out.stderr, out.stderr
