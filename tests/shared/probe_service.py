"""A minimal real service for runner tests: publishes a ClockState-free heartbeat as Status messages.

It uses the real runner (``run_main``), so SIGTERM handling, liveliness and the status queryable are
the production code paths.
"""

import sys

from shared import keys
from shared.schemas import Header, PointCloud
from shared.service import run_main
from shared.settings import ServiceSettings


def main(svc):
    pub = svc.publisher(keys.cloud(svc.settings.robot, "probe"), PointCloud)

    def loop():
        seq = 0
        while not svc.wait(0.05):
            pub.put(PointCloud.empty(Header(stamp_ns=0, frame_id="probe", seq=seq)))
            svc.stats.inc("ticks")
            seq += 1

    svc.thread(loop, "probe-loop")


if __name__ == "__main__":
    sys.exit(run_main("probe", ServiceSettings, main))
