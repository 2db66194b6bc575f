"""Install the project's runtime dependencies (and the export extra) from pyproject.toml.

Run by deploy/Dockerfile before the code is copied, so that layer is rebuilt only when
pyproject.toml or the constraints change. torch is installed before this, in its own layer, from
the index the image is built for (CPU or CUDA): it is left out of the list here, and checked to be
the same torch afterwards, since pip would otherwise swap in another build when the first one does
not satisfy pyproject's range (a CPU image taking the default index's several-GB CUDA torch).

``--constraints FILE`` (the Dockerfile passes deploy/constraints.txt) holds every package of that
install to the version it names, so an image built next year gets the versions this one was tested
with instead of whatever the index holds then. ``--freeze`` writes that file from the environment it
runs in: every package the runtime and export requirements pull in, torch and what only torch
needs left out (its layer decides those), each at its installed version::

    .venv/bin/python deploy/install_deps.py --freeze > deploy/constraints.txt
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tomllib
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

TORCH = "torch"


def requirements(pyproject: Path) -> list[str]:
    """The runtime and export requirements, torch left out."""
    with open(pyproject, "rb") as f:
        project = tomllib.load(f)["project"]
    deps = project["dependencies"] + project.get("optional-dependencies", {}).get("export", [])
    return [d for d in deps if _name(d) != TORCH]


def _name(requirement: str) -> str:
    """A requirement's project name, normalised as pip compares them (PEP 503)."""
    for i, c in enumerate(requirement):
        if not (c.isalnum() or c in "-_."):
            requirement = requirement[:i]
            break
    return requirement.lower().replace("_", "-").replace(".", "-")


def _installed(name: str) -> tuple[str, list[str]] | None:
    """Version and Requires-Dist of an installed distribution, None if it is not installed."""
    try:
        dist = metadata.distribution(name)
    except metadata.PackageNotFoundError:
        return None
    return dist.version, list(dist.requires or [])


def closure(roots: list[str], lookup: Callable[[str], tuple[str, list[str]] | None] = _installed,
            skip: frozenset[str] = frozenset({TORCH})) -> dict[str, str]:
    """Name -> installed version of every distribution ``roots`` pull in, as the markers of this
    interpreter and platform select them (extras followed), never going through ``skip``.

    A requirement that is not installed is an error naming it and who asked for it: the file would
    otherwise leave it free.
    """
    from packaging.requirements import Requirement  # the freeze runs in a dev venv, never in the build

    found: dict[str, str] = {}
    todo: list[tuple[Requirement, str, set[str]]] = [(Requirement(r), "pyproject.toml", set()) for r in roots]
    seen: set[tuple[str, frozenset[str]]] = set()
    while todo:
        req, parent, parent_extras = todo.pop()
        env = [{"extra": e} for e in parent_extras] or [{"extra": ""}]
        if req.marker is not None and not any(req.marker.evaluate(e) for e in env):
            continue
        name = _name(req.name)
        if name in skip or (name, frozenset(req.extras)) in seen:
            continue
        seen.add((name, frozenset(req.extras)))
        got = lookup(name)
        if got is None:
            raise SystemExit(f"install_deps --freeze: {name} (required by {parent}) is not installed here")
        version, requires = got
        found[name] = version
        todo.extend((Requirement(r), name, set(req.extras)) for r in requires)
    return found


def freeze(pyproject: Path, lookup=_installed) -> str:
    """The constraints file's text for the environment ``lookup`` describes."""
    pins = closure(requirements(pyproject), lookup)
    head = ["# Exact versions for the image's dependency layer (deploy/install_deps.py --constraints).",
            "# Made by `.venv/bin/python deploy/install_deps.py --freeze > deploy/constraints.txt` in a venv",
            f"# where `make test` passed (Python {sys.version_info.major}.{sys.version_info.minor}, as the image's).",
            "# torch is not here: its layer installs TORCH_VERSION."]
    return "\n".join(head + [f"{n}=={v}" for n, v in sorted(pins.items())]) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="install the runtime dependencies of pyproject.toml (torch left "
                                             "to its own layer), or write the constraints file that pins them")
    ap.add_argument("--pyproject", type=Path, default=Path("pyproject.toml"), help="default: %(default)s")
    ap.add_argument("--constraints", type=Path, default=None,
                    help="hold the install to this file's versions (pip -c); default: none, the newest that fit")
    ap.add_argument("--freeze", action="store_true",
                    help="print the constraints for this environment instead of installing anything")
    args = ap.parse_args(argv)
    if args.freeze:
        sys.stdout.write(freeze(args.pyproject))
        return 0
    try:
        torch_before = metadata.version(TORCH)
    except metadata.PackageNotFoundError:
        print("install_deps: torch is not installed: the Dockerfile installs it first, from TORCH_INDEX",
              file=sys.stderr)
        return 1
    pin = []
    if args.constraints is not None:
        if not args.constraints.is_file():
            print(f"install_deps: --constraints {args.constraints}: no such file", file=sys.stderr)
            return 1
        pin = ["-c", str(args.constraints)]
    subprocess.check_call([sys.executable, "-m", "pip", "install", *pin, *requirements(args.pyproject)])
    torch_after = metadata.version(TORCH)
    if torch_after != torch_before:
        print(f"install_deps: a dependency replaced torch {torch_before} with {torch_after}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
