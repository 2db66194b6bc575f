"""``python -m services.sync``: pair camera images with LiDAR frames into SyncedFrame messages."""

import sys

from services.sync.service import SyncSettings, main
from shared.service import run_main

if __name__ == "__main__":
    sys.exit(run_main("sync", SyncSettings, main, description=__doc__))
