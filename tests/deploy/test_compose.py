"""docker-compose.yml: valid against the Compose Specification, and every setting it gives a service
is one that service has, with a value it accepts."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import json
import os
import re

import pytest
import yaml
from pydantic import ValidationError

from shared.settings import ServiceSettings
from shared.testing import REPO
from tests.deploy.dockerkit import compose_clis

COMPOSE = REPO / "docker-compose.yml"
SPEC = REPO.parent / "shared" / "reference" / "compose-spec" / "compose-spec.json"
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def _doc(env: dict[str, str] | None = None) -> dict:
    """The compose file as compose reads it: ${VAR:-default} interpolated (defaults unless ``env``)."""
    text = _VAR.sub(lambda m: (env or {}).get(m.group(1)) or m.group(2) or "", COMPOSE.read_text())
    return yaml.safe_load(text)


def _services() -> dict[str, dict]:
    return _doc()["services"]


def _env_of(spec: dict) -> dict[str, str]:
    env: dict[str, str] = {}
    for f in spec.get("env_file") or []:
        for line in (REPO / f).read_text().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                k, sep, v = line.partition("=")
                assert sep, f"{f}: {line!r} is not KEY=VALUE"
                env[k] = v
    env.update({k: str(v) for k, v in (spec.get("environment") or {}).items()})
    return env


def _module(spec: dict) -> str:
    cmd = spec["command"]
    if isinstance(cmd, list) and cmd[:2] == ["nice", "-n"]:  # a lower priority, then the program
        assert cmd[2].lstrip("-").isdigit(), f"command {cmd}: nice needs a number"
        cmd = cmd[3:]
    assert isinstance(cmd, list) and cmd[:2] == ["python", "-m"], f"command {cmd} is not python -m <module>"
    return cmd[2]


def _settings_class(module: str) -> type[ServiceSettings]:
    mod = importlib.import_module(f"{module}.service")
    found = [c for _, c in inspect.getmembers(mod, inspect.isclass)
             if issubclass(c, ServiceSettings) and c is not ServiceSettings and c.__module__ == mod.__name__]
    assert len(found) == 1, f"{module}.service defines {len(found)} settings classes"
    return found[0]


def test_compose_file_validates_against_the_compose_specification():
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is not installed (dev extra)")
    schema = json.loads(SPEC.read_text())
    jsonschema.Draft7Validator.check_schema(schema)
    errors = sorted(jsonschema.Draft7Validator(schema).iter_errors(_doc()), key=lambda e: list(e.path))
    assert not errors, "\n".join(f"{'/'.join(map(str, e.path))}: {e.message}" for e in errors)


def test_every_compose_front_end_here_accepts_the_file_with_each_profile():
    """The schema is the newest Compose's; a robot's Compose may be older: Debian 12's and Ubuntu
    22.04's package is v1.29, which refused the file outright while it had a top-level ``name:``.
    Each Compose found here parses and interpolates the file as it would for ``up`` (no engine needed)."""
    import subprocess

    clis = compose_clis()
    if not clis:
        pytest.skip("no Compose here (neither `docker compose` nor `docker-compose` answers `version`)")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("COMPOSE_", "CABBAGE_"))}
    for cli in clis:
        for profiles in (["robot"], ["sim"], ["sim", "gpu"]):
            args = [a for p in profiles for a in ("--profile", p)]
            r = subprocess.run([*cli, "-f", str(COMPOSE), "--project-directory", str(REPO), *args, "config"],
                               check=False, capture_output=True, text=True, env=env, cwd=REPO)
            assert r.returncode == 0, f"{' '.join(cli)} {' '.join(args)} config: {r.stderr.strip()}"
            doc = yaml.safe_load(r.stdout)
            assert {"router", "detector"} <= set(doc["services"]), (cli, profiles)
            assert doc.get("name", "cabbage") == "cabbage"  # v2 prints the project name (.env); v1 does not


def test_the_validator_rejects_a_broken_compose_file():
    """The schema check above can fail: a misspelt key and a command of the wrong type are caught."""
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is not installed (dev extra)")
    doc = _doc()
    doc["services"]["sync"]["command"] = 42
    doc["services"]["sync"]["helthcheck"] = {}
    errors = list(jsonschema.Draft7Validator(json.loads(SPEC.read_text())).iter_errors(doc))
    assert len(errors) >= 2


@pytest.mark.parametrize("name", sorted(n for n in _services() if n != "mid40-sim"))
def test_every_service_setting_is_a_real_field_with_a_valid_value(name, monkeypatch):
    spec = _services()[name]
    module = _module(spec)
    assert importlib.util.find_spec(f"{module}.__main__") is not None, f"{name}: {module} has no __main__"
    cls = _settings_class(module)
    env = _env_of(spec)
    fields = {f"CABBAGE_{f.upper()}" for f in cls.model_fields}
    unknown = sorted(k for k in env if k.startswith("CABBAGE_") and k not in fields)
    assert not unknown, f"{name}: {unknown} are not settings of {cls.__name__}"
    for k in list(os.environ):
        if k.startswith("CABBAGE_"):
            monkeypatch.delenv(k)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    try:
        cls()
    except ValidationError as exc:
        pytest.fail(f"{name}: {cls.__name__} refuses the compose settings: {exc}")


BUS_SERVICES = sorted(n for n in _services() if n != "mid40-sim")  # mid40-sim is a simulated sensor


@pytest.mark.parametrize("name", BUS_SERVICES)
def test_every_service_has_a_healthcheck_asking_its_own_status_and_a_restart_policy(name):
    spec = _services()[name]
    test = spec["healthcheck"]["test"]
    service = _module(spec).rsplit(".", 1)[-1]
    assert test[:4] == ["CMD", "python", "-m", "shared.healthcheck"] and test[4] == service
    assert spec["restart"] == "unless-stopped"
    if name != "router":
        assert spec["depends_on"]["router"]["condition"] == "service_healthy"
        assert spec["ipc"] == "service:router"  # one /dev/shm for Zenoh's shared memory
    # Zenoh locks its shared-memory segments: without IPC_LOCK a container's lock limit (8 MiB)
    # fails them with ENOMEM and every payload is copied (0 of 30 images arrived as shared memory
    # in the detector's container, 30 of 30 with it; deploy/README.md, "Shared memory")
    assert "IPC_LOCK" in spec.get("cap_add", []), name
    # And no other of root's powers: the router's own is reading its key, another user's file.
    assert spec["cap_drop"] == ["ALL"] and "no-new-privileges:true" in spec["security_opt"], name
    assert set(spec["cap_add"]) == ({"IPC_LOCK", "DAC_OVERRIDE"} if name == "router" else {"IPC_LOCK"}), name


def test_healthchecks_run_on_engines_before_docker_25():
    """Compose refuses ``start_interval`` on an engine older than Docker 25 (API 1.44): "can't set
    healthcheck.start_interval as feature require Docker Engine v25 or later" (docker/compose #11360).
    Without it the first check runs one ``interval`` after the start: a service that others wait for
    (``condition: service_healthy``) is checked often enough to start by, the rest less often (each
    check is an exec, 0.18 s of CPU)."""
    services = _services()
    waited_for = {dep for spec in services.values() for dep, cond in (spec.get("depends_on") or {}).items()
                  if isinstance(cond, dict) and cond.get("condition") == "service_healthy"}
    assert waited_for == {"router"}, waited_for
    for name, spec in services.items():
        check = spec.get("healthcheck") or {}
        assert "start_interval" not in check, name
        if check:
            limit = 10 if name in waited_for else 30
            assert float(check["interval"].rstrip("s")) <= limit, (name, check["interval"])


def test_a_niced_service_yields_in_a_container_too():
    """``nice`` ranks threads within one container; between containers the engine shares the CPU by
    cgroup weight. A service the file nices (the simulator's truth) must carry a weight as low."""
    niced = {name: spec for name, spec in _services().items() if spec["command"][0] == "nice"}
    assert niced, "no niced service: the simulator's truth publisher was niced"
    for name, spec in niced.items():
        level = int(spec["command"][spec["command"].index("-n") + 1])
        weight = round(1024 / 1.25 ** level)  # the kernel's nice-to-weight table: about 1.25x a level
        assert spec.get("cpu_shares") is not None and spec["cpu_shares"] <= 1.1 * weight, (name, spec.get("cpu_shares"))


def test_the_build_context_leaves_out_keys_and_the_working_tree(tmp_path):
    """The context filter sits at the root as ``.dockerignore``, the one file every builder reads:
    the legacy builder (Docker 20.10's default), the docker SDK and Compose v1 ignore a
    ``<Dockerfile>.dockerignore``, and with only that the keys in deploy/certs went into the image
    (``COPY deploy/``). Checked with the SDK's own matcher over a tree laid out like a robot's."""
    from docker.utils.build import exclude_paths

    assert not (REPO / "deploy" / "Dockerfile.dockerignore").exists()  # BuildKit would prefer it
    keep = ["pyproject.toml", "README.md", "docker-compose.yml", "deploy/Dockerfile", "deploy/install_deps.py",
            "deploy/constraints.txt",
            "deploy/zenoh/router.json5", "shared/cli.py", "services/lidar/core.py"]
    drop = ["deploy/certs/README.txt", "deploy/certs/ca.key", "deploy/certs/ca.pem", "deploy/certs/farm.key", "deploy/extra.key",
            "shared/__pycache__/cli.cpython-311.pyc", ".venv/bin/python", "runs/detector/best.pt",
            "tests/e2e/test_sim_stack.py", ".git/HEAD", "farm.db"]
    for f in keep + drop:
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f).write_text("x")
    patterns = [ln.strip() for ln in (REPO / ".dockerignore").read_text().splitlines()
                if ln.strip() and not ln.lstrip().startswith("#")]
    sent = exclude_paths(str(tmp_path), patterns)
    missing = [f for f in keep if f not in sent]
    assert not missing, f"the Dockerfile needs these and .dockerignore leaves them out: {missing}"
    leaked = sorted(f for f in sent if f in drop or f.startswith("deploy/certs/"))
    assert not leaked, f".dockerignore lets these into the build context: {leaked}"


def test_profiles_swap_the_sensors_and_leave_the_pipeline():
    svc = _services()

    def active(*profiles):
        return sorted(n for n, s in svc.items() if not s.get("profiles") or set(s["profiles"]) & set(profiles))

    assert active("robot") == ["camera", "detector", "fusion", "lidar", "router", "sync"]
    assert active("sim") == ["camera-sim", "detector", "fusion-sim", "lidar-sim", "mid40-sim", "router", "sim", "sync-sim"]
    assert "detector-gpu" in active("sim", "gpu")
    gpu = svc["detector-gpu"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert gpu["capabilities"] == ["gpu"] and "gpu" in svc["detector-gpu"]["profiles"]


def test_the_gpu_detector_has_an_image_of_its_own_with_a_cuda_torch():
    """The image of every other service holds a CPU-only torch, on which the detector refuses
    cuda:0: the gpu profile must build and run another image, and ask the Dockerfile for CUDA."""
    svc = _services()
    gpu, cpu = svc["detector-gpu"], svc["detector"]
    assert gpu["image"] != cpu["image"] and ":gpu" in gpu["image"]
    args = gpu["build"]["args"]
    assert args["TORCH_VARIANT"] == "cuda" and "whl/cpu" not in args["TORCH_INDEX"]
    assert "args" not in cpu["build"]  # the Dockerfile's defaults: the CPU index, TORCH_VARIANT=cpu
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    assert "ARG TORCH_VARIANT=cpu" in dockerfile and "ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu" in dockerfile


def test_install_deps_leaves_torch_to_its_own_layer():
    """pyproject's torch range is not satisfied by a newer TORCH_VERSION: pip would then replace
    the image's torch with the default index's (a CUDA build on a CPU image)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("install_deps", REPO / "deploy" / "install_deps.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    reqs = mod.requirements(REPO / "pyproject.toml")
    assert not [r for r in reqs if r.lower().startswith("torch")]
    assert any(r.startswith("onnxruntime") for r in reqs) and any(r.startswith("eclipse-zenoh") for r in reqs)
    assert mod._name("Torch>=2.2") == "torch" and mod._name("pydantic_settings>=2.7") == "pydantic-settings"


def test_network_layout_keeps_plain_tcp_on_the_robot():
    svc = _services()
    assert svc["lidar"]["network_mode"] == "host" and svc["lidar-sim"]["network_mode"] == "host"
    assert _env_of(svc["lidar"])["CABBAGE_ZENOH_CONNECT"] == "tcp/127.0.0.1:7447"
    ports = svc["router"]["ports"]
    assert "127.0.0.1:7447:7447" in ports, "the plain-TCP door must be published on the loopback only"
    assert [p for p in ports if p.endswith(":7447") and not p.startswith("127.0.0.1:")] == []
    assert "7448:7448" in ports
    assert svc["router"]["ipc"] == "shareable" and svc["router"]["shm_size"]
    assert svc["camera"]["devices"] == ["/dev/video0:/dev/video0"]
    for name, s in svc.items():
        if name != "router" and s.get("network_mode") != "host":
            assert _env_of(s)["CABBAGE_ZENOH_CONNECT"] == "tcp/router:7447", name


def test_the_stack_launcher_reads_the_same_graph():
    """`cabbage up` (services/stack) loads this file: every node keeps its command and settings."""
    from services.stack import graph
    nodes = {n.name: n for n in graph.load_graph(COMPOSE, ["sim"], env={})}
    assert sorted(nodes) == ["camera-sim", "detector", "fusion-sim", "lidar-sim", "mid40-sim", "router", "sim",
                             "sync-sim"]
    assert nodes["router"].command[:3] == ["python", "-m", "services.router"]
    scene = nodes["camera-sim"].env["CABBAGE_SOURCE"]
    assert scene.startswith("sim://") and nodes["sim"].env["CABBAGE_SIM_URL"] == scene  # one field for all
    mid40 = nodes["mid40-sim"].command
    assert mid40[mid40.index("--scene") + 1] == scene
    assert "mid40-sim" in nodes["lidar-sim"].depends_on
    assert graph.load_graph(COMPOSE, ["sim"], env={})[0].name == "router"  # started first


def test_sim_calibration_is_the_simulators_rig(tmp_path):
    """deploy/calib/sim is what `cabbage fusion sim-calib` writes now: the sim's rig has not drifted."""
    import subprocess
    import sys

    # the sim profile's camera renders at quarter size (&scale=0.25 in its scene URL)
    out = subprocess.run([sys.executable, "-m", "shared.cli", "fusion", "sim-calib", "--out", str(tmp_path), "--scale", "0.25"],
                         cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    for name in ("camera_info.yaml", "extrinsic.yaml"):
        committed = yaml.safe_load((REPO / "deploy" / "calib" / "sim" / name).read_text())
        assert yaml.safe_load((tmp_path / name).read_text()) == committed, \
            f"deploy/calib/sim/{name} is stale: run `cabbage fusion sim-calib --out deploy/calib/sim --scale 0.25`"
    env = _env_of(_services()["fusion-sim"])
    assert env["CABBAGE_CAMERA_INFO"] == "deploy/calib/sim/camera_info.yaml"


def test_the_simulated_field_hands_fusion_every_point():
    """sync-sim's window covers the whole 10 Hz stream (75 ms before each image, 25 after), and
    fusion-sim deskews it by odometry; the robot's sync keeps +-25 ms (no odometry there by default)."""
    from services.sync.service import SyncSettings, params_from

    svc = _services()
    env = _env_of(svc["sync-sim"])
    p = params_from(SyncSettings(**{k[len("CABBAGE_"):].lower(): v for k, v in env.items()
                                    if k[len("CABBAGE_"):].lower() in SyncSettings.model_fields}))
    assert p.mode == "window" and p.window_ns + p.window_ahead_ns == 100_000_000 and p.window_ahead_ns == 25_000_000
    assert _env_of(svc["sync"])["CABBAGE_WINDOW_MS"] == "25"
    assert _env_of(svc["fusion-sim"])["CABBAGE_ODOMETRY"] == "true"
    assert svc["sync-sim"]["command"] == svc["sync"]["command"]


def test_the_virtual_mid40_is_where_lidar_sim_looks_for_it():
    svc = _services()
    cmd = svc["mid40-sim"]["command"]
    env = _env_of(svc["lidar-sim"])
    assert cmd[:5] == ["python", "-m", "shared.cli", "lidar", "virtual"]
    assert cmd[cmd.index("--ip") + 1] == env["CABBAGE_DEVICE_IP"] == "127.0.0.1"
    assert cmd[cmd.index("--cmd-port") + 1] == env["CABBAGE_DEVICE_CMD_PORT"]
    assert svc["mid40-sim"]["network_mode"] == svc["lidar-sim"]["network_mode"] == "host"
    from shared.cli import build_parser

    build_parser().parse_args(cmd[3:])  # the command line is one `cabbage lidar virtual` accepts
