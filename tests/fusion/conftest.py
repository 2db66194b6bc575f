"""Shared fixtures of the fusion tests."""

import pytest

from services.fusion import synthetic as sy
from services.fusion.calib_io import write_camera_info, write_extrinsic

CAM = sy.paper_camera()
EXT = sy.rig_extrinsic(0.08)


@pytest.fixture
def calib(tmp_path):
    """camera.yaml + extrinsic.yaml of the paper's camera on an 8 cm rig, in a temporary folder."""
    write_camera_info(tmp_path / "camera.yaml", CAM)
    write_extrinsic(tmp_path / "extrinsic.yaml", EXT)
    return tmp_path
