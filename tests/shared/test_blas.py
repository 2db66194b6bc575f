"""NumPy's BLAS on one thread in every process of ours unless told otherwise (shared.blas)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from shared import blas
from shared.testing import REPO, peer_env

# what a service sees of its BLAS from inside its main: the runner has applied blas_threads by then
_PROBE = r"""
import json, os, signal, sys
from threadpoolctl import threadpool_info
from shared.service import run_main
from shared.settings import ServiceSettings

def main(svc):
    libs = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    print(json.dumps({"blas": libs, "env": os.environ.get("OPENBLAS_NUM_THREADS")}), flush=True)
    os.kill(os.getpid(), signal.SIGTERM)

sys.exit(run_main("blasprobe", ServiceSettings, main, argv=sys.argv[1:]))
"""

_DEFAULT = r"""
import json, numpy
from threadpoolctl import threadpool_info
print(json.dumps([i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]))
"""


# whatever the machine exports: the probe and the library's own count see only what a test gives
_THREAD_VARS = ("CABBAGE_BLAS_THREADS", "OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def _env(**env: str) -> dict[str, str]:
    base = {k: v for k, v in peer_env(CABBAGE_ROBOT="blasbot").items() if k not in _THREAD_VARS}
    # OpenBLAS told to start with 3 threads, whatever the cores: a cap that did nothing shows
    return {**base, "OPENBLAS_NUM_THREADS": "3", **env}


def _probe(*argv: str, **env: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROBE, *argv], cwd=REPO, env=_env(**env),
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _library_default() -> list[int]:
    out = subprocess.run([sys.executable, "-c", _DEFAULT], cwd=REPO, env=_env(), capture_output=True, text=True,
                         timeout=60, check=True)
    return json.loads(out.stdout)


def test_a_service_runs_numpys_blas_on_one_thread_by_default():
    seen = _probe()
    assert seen["blas"] and set(seen["blas"]) == {1}, seen  # NumPy's OpenBLAS, at least
    assert seen["env"] == "3"  # the environment is left to what a child process sets for itself


def test_blas_threads_is_a_setting_and_0_leaves_the_librarys_own_count():
    assert set(_probe(CABBAGE_BLAS_THREADS="2")["blas"]) == {2}
    assert _probe("--set", "blas_threads=0")["blas"] == _library_default() != [1] * len(_library_default())


def test_the_virtual_mid40_a_command_run_as_a_service_reads_the_same_variable():
    out = subprocess.run([sys.executable, "-m", "shared.cli", "lidar", "virtual", "--duration", "0.1"], cwd=REPO,
                         env=_env(CABBAGE_BLAS_THREADS="many"), capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2, out
    assert "CABBAGE_BLAS_THREADS='many': want a whole number of threads" in out.stderr, out.stderr


def test_limit_threads_caps_what_is_loaded_and_refuses_a_negative_count():
    import numpy  # noqa: F401  (loaded: there is a library to cap)
    from threadpoolctl import threadpool_info, threadpool_limits

    with threadpool_limits(limits=3, user_api="blas"):  # from three; put back after
        libs = blas.limit_threads(1)
        assert libs and all(i["num_threads"] == 1 for i in libs)
        assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")
    with pytest.raises(ValueError, match="0 .* or more"):
        blas.limit_threads(-1)
    assert blas.limit_threads(0) == []


@pytest.mark.parametrize("raw, want", [("", 1), (" 3 ", 3), ("0", 0)])
def test_threads_from_env(monkeypatch, raw, want):
    monkeypatch.setenv(blas.ENV, raw)
    assert blas.threads_from_env() == want


@pytest.mark.parametrize("raw", ["many", "-1", "1.5"])
def test_threads_from_env_names_the_variable(monkeypatch, raw):
    monkeypatch.setenv(blas.ENV, raw)
    with pytest.raises(ValueError, match=f"CABBAGE_BLAS_THREADS={raw!r}"):
        blas.threads_from_env()


def test_the_observer_of_demo_and_benches_caps_its_blas_too(monkeypatch):
    """`cabbage demo` / `bench stack` / `bench soak` cast the truth's rays in their own process."""
    import argparse

    from threadpoolctl import threadpool_info, threadpool_limits

    from services.stack import demo

    monkeypatch.setenv("CABBAGE_BLAS_THREADS", "many")
    with pytest.raises(blas.BlasThreadsError, match="CABBAGE_BLAS_THREADS='many'"), \
            demo.observed_stack(argparse.Namespace()):
        raise AssertionError("a stack started")
    monkeypatch.setenv("CABBAGE_BLAS_THREADS", "1")

    class Reached(Exception):
        pass

    def graph(args, profiles):  # the first thing after the cap: stop there, no stack is started
        assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")
        raise Reached

    monkeypatch.setattr(demo, "local_graph", graph)
    # three threads on the way in (put back after): a cap that did nothing shows
    with threadpool_limits(limits=3, user_api="blas"), pytest.raises(Reached), \
            demo.observed_stack(argparse.Namespace(profile=[])):
        raise AssertionError("a stack started")


def test_an_openmp_build_is_named_with_what_to_set(monkeypatch, caplog):
    import threadpoolctl

    fake = [{"user_api": "blas", "internal_api": "openblas", "prefix": "libopenblas", "num_threads": 1,
             "filepath": "/usr/lib/libopenblas.so.0", "threading_layer": "openmp"}]
    monkeypatch.setattr(threadpoolctl, "threadpool_info", lambda: fake)
    monkeypatch.setattr(threadpoolctl, "threadpool_limits", lambda **kw: None)
    with caplog.at_level("WARNING", logger="cabbage.blas"):
        blas.limit_threads(1)
    assert "/usr/lib/libopenblas.so.0 is an OpenMP build" in caplog.text
    assert "OMP_NUM_THREADS=1" in caplog.text
