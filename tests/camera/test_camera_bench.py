"""``cabbage bench camera`` runs end to end (encode part here; with the latency runs under -m bench)."""

import pytest

from shared.cli import main


def test_bench_camera_encode_part(capsys):
    assert main(["bench", "camera", "--repeat", "1", "--seconds", "0"]) == 0
    out = capsys.readouterr().out
    assert "1624x1240" in out
    names = [line.split()[0] for line in out.splitlines()[2:] if line.strip()]
    assert names[:4] == ["jpeg", "jpeg", "jpeg", "bgr8"]


@pytest.mark.bench
def test_bench_camera_full(capsys):
    assert main(["bench", "camera"]) == 0
    print(capsys.readouterr().out)
