"""``python -m services.detector``: detect cabbages in synced frames (or camera images) with SCEW-YOLOv8."""

import sys

from services.detector.service import DetectorSettings, main
from shared.service import run_main

if __name__ == "__main__":
    sys.exit(run_main("detector", DetectorSettings, main, description=__doc__))
