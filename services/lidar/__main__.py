"""``python -m services.lidar``: the LiDAR service (settings from CABBAGE_* and --config)."""

import sys

from shared.service import run_main

from .service import LidarSettings, main

if __name__ == "__main__":
    sys.exit(run_main("lidar", LidarSettings, main,
                      description="Livox Mid-40 (SDK 1 over UDP, or an .lvx replay) -> PointCloud frames "
                                  "on host time and the clock estimator's state, on Zenoh."))
