"""Shared fixtures of the calibration tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def sim_data():
    """A still field from the simulator: 10 s of Mid-40 rosette (1,000,000 points), one camera frame,
    the true extrinsic and an initial guess 3 degrees and 5 cm off it."""
    from services.calib.simdata import make_sim_data

    return make_sim_data(seconds=10.0, seed=3, init_angle_deg=3.0, init_offset_m=0.05, init_seed=1)
