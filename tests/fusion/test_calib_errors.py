"""The fusion process refuses missing or unusable calibration in one line naming the file, its setting
and the command that makes it (a real process, as compose and ``cabbage up`` start it)."""

import subprocess
import sys

import pytest

from shared.testing import REPO, peer_env

SIM = REPO / "deploy/calib/sim"


def _fusion(tmp_path, camera_info, extrinsic):
    env = peer_env(CABBAGE_ROBOT="calerr", CABBAGE_CAMERA_INFO=str(camera_info).format(tmp=tmp_path),
                   CABBAGE_EXTRINSIC=str(extrinsic).format(tmp=tmp_path))
    return subprocess.run([sys.executable, "-m", "services.fusion"], check=False, cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("camera_info, extrinsic, needle", [
    ("{tmp}/camera_info.yaml", SIM / "extrinsic.yaml",
     "camera_info.yaml: cannot read: No such file or directory (CABBAGE_CAMERA_INFO; cabbage calib intrinsics"),
    (SIM / "camera_info.yaml", "{tmp}/extrinsic.yaml",
     "extrinsic.yaml: cannot read: No such file or directory (CABBAGE_EXTRINSIC; cabbage calib extrinsics"),
    (SIM / "extrinsic.yaml", SIM / "camera_info.yaml",  # the two swapped
     "extrinsic.yaml: missing key 'image_width' (CABBAGE_CAMERA_INFO;"),
])
def test_bad_calibration_is_one_line_naming_its_setting(tmp_path, camera_info, extrinsic, needle):
    proc = _fusion(tmp_path, camera_info, extrinsic)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("fusion: bad calibration: ") and needle in last, proc.stderr


def test_a_missing_lidar_in_child_names_its_setting(tmp_path):
    env = peer_env(CABBAGE_ROBOT="calerr", CABBAGE_CAMERA_INFO=str(SIM / "camera_info.yaml"),
                   CABBAGE_EXTRINSIC=str(SIM / "extrinsic.yaml"), CABBAGE_ODOMETRY="true",
                   CABBAGE_LIDAR_IN_CHILD=str(tmp_path / "base_link.yaml"))
    proc = subprocess.run([sys.executable, "-m", "services.fusion"], check=False, cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert last.startswith("fusion: bad lidar_in_child: ") and last.endswith(
        "base_link.yaml: cannot read: No such file or directory (CABBAGE_LIDAR_IN_CHILD)"), proc.stderr
