"""Install the project's runtime dependencies (and the export extra) from pyproject.toml.

Run by deploy/Dockerfile before the code is copied, so that layer is rebuilt only when
pyproject.toml changes. torch is installed before this, from the CPU wheel index.
"""

import subprocess
import sys
import tomllib

with open("pyproject.toml", "rb") as f:
    project = tomllib.load(f)["project"]
deps = project["dependencies"] + project.get("optional-dependencies", {}).get("export", [])
subprocess.check_call([sys.executable, "-m", "pip", "install", *deps])
