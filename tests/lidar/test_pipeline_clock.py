"""The pipeline's packet-duration correction before clock estimation, for every point format."""

import numpy as np
import pytest

from services.lidar import protocol as p
from services.lidar.pipeline import LidarPipeline


@pytest.mark.parametrize("data_type", sorted(p.POINTS_PER_PACKET))
def test_a_packet_sent_as_its_last_point_is_measured_is_stamped_at_its_first(data_type):
    """No network delay: the packet leaves (n - 1) point intervals after its first point, n being
    100, 96 or 48 by format; the converted stamp is the first point's true host time."""
    n = p.POINTS_PER_PACKET[data_type]
    pts = np.zeros(n, p.POINT_DTYPES[data_type])
    dur = (n - 1) * p.MID40_POINT_INTERVAL_NS
    host0, dev0 = 1_700_000_000_000_000_000, 5_000_000_000
    pipe = LidarPipeline(keep_no_returns=True)
    frames = []
    for k in range(300):  # 0.3 s of 1 ms packets
        dev = dev0 + k * 1_000_000
        frames += pipe.process(p.encode_packet(pts, dev, data_type=data_type), host0 + (dev - dev0) + dur)
    assert len(frames) >= 2
    for f in frames:  # each frame's stamp: its first point's true host time
        assert abs(f.stamp_ns - (host0 + (f.device_stamp_ns - dev0))) <= 1_000, (data_type, f.stamp_ns - host0)
