"""deploy/constraints.txt: the image's dependency layer held to the versions the tests passed with."""

from __future__ import annotations

import importlib.util
import re
import tomllib

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.version import Version

from shared.testing import REPO


def _install_deps():
    spec = importlib.util.spec_from_file_location("install_deps", REPO / "deploy" / "install_deps.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pins() -> dict[str, str]:
    pins = {}
    for line in (REPO / "deploy" / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            m = re.fullmatch(r"([a-z0-9-]+)==([0-9][0-9A-Za-z.+-]*)", line.strip())
            assert m, f"deploy/constraints.txt: {line!r} is not name==version (normalised name)"
            pins[m[1]] = m[2]
    return pins


def test_every_pin_is_within_pyproject_and_every_requirement_is_pinned():
    mod = _install_deps()
    pins = _pins()
    reqs = [Requirement(r) for r in mod.requirements(REPO / "pyproject.toml")]
    assert len(reqs) >= 12
    for r in reqs:
        name = mod._name(r.name)
        assert name in pins, f"{name} is a requirement of the image and deploy/constraints.txt leaves it free"
        assert Version(pins[name]) in r.specifier, f"{name}=={pins[name]} is outside pyproject's {r}"
    # torch and what only torch needs belong to the torch layer (TORCH_VERSION from TORCH_INDEX)
    assert "torch" not in pins and not [n for n in pins if n.startswith("nvidia-")]


def test_the_dockerfile_installs_through_the_constraints():
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    copy = dockerfile.index("deploy/constraints.txt deploy/")
    run = dockerfile.index('RUN python deploy/install_deps.py ${CONSTRAINTS:+--constraints "$CONSTRAINTS"}')
    assert "ARG CONSTRAINTS=deploy/constraints.txt" in dockerfile and copy < run
    assert run < dockerfile.index("COPY shared/ shared/")  # before the code: its layer is cached


def _fake(dists: dict[str, tuple[str, list[str]]]):
    return lambda name: dists.get(name)


def test_freeze_walks_requirements_through_markers_and_extras_and_not_through_torch(tmp_path):
    mod = _install_deps()
    dists = {
        "app-dep": ("1.0", ["leaf>=1", 'winonly; sys_platform == "win32"', 'opt; extra == "fast"',
                            "Mixed_Case.Name"]),
        "leaf": ("2.3.1", []),
        "mixed-case-name": ("0.5", ["leaf"]),
        "withextra": ("4.0", ['boost; extra == "speed"']),
        "boost": ("0.9", []),
        "torch": ("2.13.0", ["sympy", "filelock"]),
        "sympy": ("1.13", ["mpmath"]),
    }
    (tmp_path / "pyproject.toml").write_text(
        '[project]\nname = "x"\nversion = "0"\n'
        'dependencies = ["app-dep>=1", "withextra[speed]", "torch>=2.2"]\n'
        '[project.optional-dependencies]\nexport = []\ndev = ["pytest"]\n')
    pins = mod.closure(mod.requirements(tmp_path / "pyproject.toml"), _fake(dists))
    assert pins == {"app-dep": "1.0", "leaf": "2.3.1", "mixed-case-name": "0.5", "withextra": "4.0", "boost": "0.9"}
    text = mod.freeze(tmp_path / "pyproject.toml", _fake(dists))
    assert [ln for ln in text.splitlines() if not ln.startswith("#")] == [
        "app-dep==1.0", "boost==0.9", "leaf==2.3.1", "mixed-case-name==0.5", "withextra==4.0"]
    # a package torch needs is pinned when another requirement needs it too, with what it needs;
    # what only torch needs stays free (filelock)
    dists["app-dep"][1].append("sympy")
    dists["mpmath"] = ("1.3", [])
    pins = mod.closure(mod.requirements(tmp_path / "pyproject.toml"), _fake(dists))
    assert pins["sympy"] == "1.13" and pins["mpmath"] == "1.3" and "filelock" not in pins


def test_freeze_names_a_requirement_that_is_not_installed(tmp_path):
    mod = _install_deps()
    with pytest.raises(SystemExit, match=r"leaf \(required by app-dep\) is not installed"):
        mod.closure(["app-dep"], _fake({"app-dep": ("1.0", ["leaf"])}))


def test_install_names_a_constraints_file_that_is_missing(tmp_path, capsys):
    mod = _install_deps()
    assert mod.main(["--constraints", str(tmp_path / "nope.txt")]) == 1
    assert "nope.txt: no such file" in capsys.readouterr().err


def test_the_constraints_match_the_python_of_the_image():
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    py = re.search(r"ARG BASE_IMAGE=python:(\d+\.\d+)", dockerfile)[1]
    assert f"(Python {py}," in (REPO / "deploy" / "constraints.txt").read_text()
    with open(REPO / "pyproject.toml", "rb") as f:
        assert Version(py) in SpecifierSet(tomllib.load(f)["project"]["requires-python"])
