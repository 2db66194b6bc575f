"""``cabbage bench sync`` runs end to end (tiny sizes here; full sizes under -m bench)."""

import pytest

from services.sync.bench import workload
from shared.cli import main


def test_bench_sync_command_prints_every_configuration(capsys):
    assert main(["bench", "sync", "--messages", "400", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith(("steady", "stalled"))]
    assert {(r[0], r[1], r[2]) for r in rows} == {(w, n, q) for w in ("steady", "stalled") for n in ("2", "4")
                                                  for q in ("10", "100")}
    assert all(float(r[3]) > 0 for r in rows)


def test_workload_keeps_per_topic_order_and_rates():
    order = workload(4, 2000, stalled=False)
    for t in range(4):
        stamps = [s for topic, s in order if topic == t]
        assert stamps == sorted(stamps)
    counts = [sum(1 for topic, _ in order if topic == t) for t in range(4)]
    assert counts[0] > counts[2] > counts[3] > counts[1]  # 30, 20, 15, 10 Hz


@pytest.mark.bench
def test_bench_sync_full(capsys):
    assert main(["bench", "sync"]) == 0
    print(capsys.readouterr().out)
