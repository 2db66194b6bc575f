"""Install the project's runtime dependencies (and the export extra) from pyproject.toml.

Run by deploy/Dockerfile before the code is copied, so that layer is rebuilt only when
pyproject.toml changes. torch is installed before this, in its own layer, from the index the
image is built for (CPU or CUDA): it is left out of the list here, and checked to be the same
torch afterwards, since pip would otherwise swap in another build when the first one does not
satisfy pyproject's range (a CPU image taking the default index's several-GB CUDA torch).
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path


def requirements(pyproject: Path) -> list[str]:
    """The runtime and export requirements, torch left out."""
    with open(pyproject, "rb") as f:
        project = tomllib.load(f)["project"]
    deps = project["dependencies"] + project.get("optional-dependencies", {}).get("export", [])
    return [d for d in deps if _name(d) != "torch"]


def _name(requirement: str) -> str:
    for i, c in enumerate(requirement):
        if not (c.isalnum() or c in "-_."):
            return requirement[:i].lower().replace("_", "-")
    return requirement.lower().replace("_", "-")


def main() -> int:
    try:
        torch_before = metadata.version("torch")
    except metadata.PackageNotFoundError:
        print("install_deps: torch is not installed: the Dockerfile installs it first, from TORCH_INDEX",
              file=sys.stderr)
        return 1
    subprocess.check_call([sys.executable, "-m", "pip", "install", *requirements(Path("pyproject.toml"))])
    torch_after = metadata.version("torch")
    if torch_after != torch_before:
        print(f"install_deps: a dependency replaced torch {torch_before} with {torch_after}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
