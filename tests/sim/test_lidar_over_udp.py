"""The field through the whole LiDAR path: virtual Mid-40 (real UDP) -> lidar service -> Zenoh.

Every point of the clouds the lidar service publishes, stamped on host time by its clock
conversion, is checked against the exact scene geometry at that instant: the ranges differ by the
sensor's noise only, so the scene, the time base and the protocol all line up.
"""

import socket
import subprocess
import sys

import numpy as np
import pytest

from services.lidar.virtual import VirtualConfig, VirtualMid40
from services.sim.camera import open_point_source
from shared import keys
from shared.bus import ZenohBus
from shared.schemas import PointCloud
from shared.service import wait_for
from shared.testing import REPO, free_port, peer_env, peer_settings

URL = "sim://field?seed=4&rows=3&length=6&stage=0.7"


@pytest.mark.slow
def test_virtual_mid40_streams_the_field_and_the_clouds_match_the_scene(tmp_path):
    disc = free_port(socket.SOCK_DGRAM)
    zport = free_port()
    env = peer_env(zport, (), CABBAGE_ROBOT="r5", CABBAGE_LIDAR="mid40", CABBAGE_DISCOVERY_PORT=str(disc),
                   CABBAGE_BIND_IP="127.0.0.1", CABBAGE_STATUS_PERIOD_S="1")
    source = open_point_source(URL)
    sim = source.sim
    got: list[PointCloud] = []
    with open(tmp_path / "lidar.log", "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "services.lidar"], env=env, cwd=REPO, stdout=log,
                                stderr=subprocess.STDOUT)
    try:
        vcfg = VirtualConfig(discovery_addr=("127.0.0.1", disc), broadcast_interval_s=0.2)
        with VirtualMid40(vcfg, source), ZenohBus.open(peer_settings(connect_ports=(zport,))) as bus:
            bus.subscribe(keys.cloud("r5", "mid40"), PointCloud, got.append, mode="fifo")
            assert wait_for(lambda: len(got) >= 8, 40.0), (tmp_path / "lidar.log").read_text()[-2000:]
    finally:
        proc.terminate()
        proc.wait(10)
    cloud = got[-2]
    assert len(cloud) > 5000 and cloud.packets_lost == 0
    xyz = cloud.xyz.astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    t_s = sim.scene_time(cloud.header.stamp_ns + cloud.t_offset_ns.astype(np.int64))
    exact = sim.cast_lidar(xyz / r[:, None], t_s)
    resid = r - exact.t
    ok = np.isfinite(resid)
    assert ok.mean() > 0.99
    res = resid[ok]
    sigma = 1.4826 * np.median(np.abs(res - np.median(res)))
    # Edge points: the protocol's 1 mm steps turn a ray that grazed a leaf edge into one that
    # passes it (or the reverse), so a few residuals are the leaf-to-soil distance.
    edge = np.abs(res) > 0.1
    print(f"points {len(r)}, residual median {np.median(res) * 1000:.2f} mm, robust sigma {sigma * 1000:.2f} mm, "
          f"std {res.std() * 1000:.2f} mm, beyond 10 cm {edge.mean() * 100:.2f} %")
    # Noise of 2 cm (1 sigma) and the protocol's 1 mm steps; nothing else.
    assert abs(np.median(res)) < 0.003
    assert 0.017 < sigma < 0.023
    assert edge.mean() < 0.02
    # Leaves and soil both seen, leaves brighter at 905 nm.
    leaf = ok & (exact.owner >= 0)
    soil = ok & (exact.owner == -1)
    assert leaf.mean() > 0.1 and soil.mean() > 0.1
    assert np.median(cloud.reflectivity[leaf]) > np.median(cloud.reflectivity[soil])


@pytest.mark.slow
def test_camera_service_frames_show_the_scene_at_their_stamps(tmp_path):
    """The camera service (another process) renders sim:// frames; each published image equals a
    local render of the same URL at the image's stamp, so the two processes share scene and time."""
    from services.sim.camera import open_camera_source
    from shared.schemas import Image

    url = "sim://field?seed=4&fps=5&scale=0.25"  # parameters the camera's own sim:// parser knows
    zport = free_port()
    env = peer_env(zport, (), CABBAGE_ROBOT="r6", CABBAGE_CAM="cam0", CABBAGE_SOURCE=url, CABBAGE_ENCODING="bgr8",
                   CABBAGE_STATUS_PERIOD_S="1")
    got: list[Image] = []
    with open(tmp_path / "camera.log", "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "services.camera"], env=env, cwd=REPO, stdout=log,
                                stderr=subprocess.STDOUT)
    try:
        with ZenohBus.open(peer_settings(connect_ports=(zport,))) as bus:
            bus.subscribe(keys.image("r6", "cam0"), Image, got.append, mode="fifo")
            assert wait_for(lambda: len(got) >= 3, 40.0), (tmp_path / "camera.log").read_text()[-2000:]
    finally:
        proc.terminate()
        proc.wait(10)
    local = open_camera_source(url)
    for img in got[-2:]:
        mine = local.renderer.render(float(local.sim.scene_time(img.header.stamp_ns))).bgr
        np.testing.assert_array_equal(img.to_bgr(), mine)
