"""``python -m services.calib ...`` is ``cabbage calib ...`` (a set of tools, not a streaming service)."""

import sys

from shared.cli import main

if __name__ == "__main__":
    sys.exit(main(["calib", *sys.argv[1:]]))
