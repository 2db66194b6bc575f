"""``python -m services.router [--config deploy/zenoh/router.json5]``: the robot's Zenoh router."""

import sys

from services.router.cli import run

if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
