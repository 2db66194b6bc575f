"""A minimal real service for runner tests: publishes a ClockState-free heartbeat as Status messages.

It uses the real runner (``run_main``), so SIGTERM handling, liveliness and the status queryable are
the production code paths. ``PROBE_FAIL_AFTER=N`` makes its worker raise after N ticks (a bug
escaping a worker loop), for the tests of what the runner does then.
"""

import os
import sys

from shared import keys
from shared.schemas import Header, PointCloud
from shared.service import run_main
from shared.settings import ServiceSettings


def main(svc):
    pub = svc.publisher(keys.cloud(svc.settings.robot, "probe"), PointCloud)

    fail_after = int(os.environ.get("PROBE_FAIL_AFTER", "0"))

    def loop():
        seq = 0
        while not svc.wait(0.05):
            if fail_after and seq >= fail_after:
                raise RuntimeError(f"probe failed on purpose after {seq} ticks")
            pub.put(PointCloud.empty(Header(stamp_ns=0, frame_id="probe", seq=seq)))
            svc.stats.inc("ticks")
            seq += 1

    svc.thread(loop, "probe-loop")


if __name__ == "__main__":
    sys.exit(run_main("probe", ServiceSettings, main))
