"""``python -m services.camera``: publish frames from a source on the camera key."""

import sys

from services.camera.service import CameraSettings, main
from shared.service import run_main

if __name__ == "__main__":
    sys.exit(run_main("camera", CameraSettings, main, description=__doc__))
