"""`cabbage bench router` runs end to end with small counts (the full run: `cabbage bench router`)."""

import argparse


def test_bench_router_delivers_every_message_on_both_links_and_times_the_store(capsys):
    from services.router.bench import run_bench

    assert run_bench(argparse.Namespace(count=30, rate=60.0, store_repeat=5, health_repeat=1)) == 0
    out = capsys.readouterr().out
    assert "tcp, robot service: p50" in out and "(n=30)" in out and "mTLS + ACL, farm  : p50" in out
    assert "lost: tcp 0, tls 0" in out
    assert "synchronous=NORMAL (ours)" in out and "synchronous=FULL" in out and "healthcheck" in out
