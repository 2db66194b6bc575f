"""``python -m services.fusion``: detections + synced LiDAR frames -> 3D objects."""

import sys

from services.fusion.service import FusionSettings, main
from shared.service import run_main

if __name__ == "__main__":
    sys.exit(run_main("fusion", FusionSettings, main, description=__doc__))
