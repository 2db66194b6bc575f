"""`cabbage bench sim` as a benchmark test (off by default: ``pytest -m bench tests/sim``)."""

import json

import pytest


@pytest.mark.bench
def test_bench_sim_reports_its_figures(capsys):
    from shared.cli import main

    assert main(["bench", "sim", "--frames", "5", "--repeat", "5", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    with capsys.disabled():
        print(json.dumps(res, indent=1))
    assert res["brute_vs_culled_agree"] == 1.0  # the culled caster finds exactly the brute-force hits
    assert res["max_off_axis_deg"] <= 19.2 + 1e-9
    assert res["coverage_1s_0.5deg"] > 0.99
