"""docker-compose.yml: the robot's calibration folder (CABBAGE_CALIB) is mounted where fusion's
file paths point, in the container and for `cabbage up`, whether it is set or not."""

from __future__ import annotations

import posixpath

import pytest

from tests.deploy.test_compose import _doc

WORKDIR = "/app"  # deploy/Dockerfile


def _mount_and_files(env: dict[str, str]) -> tuple[str, str, list[str]]:
    fusion = _doc(env)["services"]["fusion"]
    (volume,) = [v for v in fusion["volumes"] if "calib" in v]
    source, target, mode = volume.split(":")
    assert mode == "ro"
    files = [fusion["environment"][k] for k in ("CABBAGE_CAMERA_INFO", "CABBAGE_EXTRINSIC")]
    return source, target, files


@pytest.mark.parametrize("env, host_folder", [({}, "./deploy/calib"),
                                              ({"CABBAGE_CALIB": "/etc/cabbage/calib"}, "/etc/cabbage/calib")])
def test_calibration_files_lie_in_the_mounted_folder(env, host_folder):
    source, target, files = _mount_and_files(env)
    assert source == host_folder  # compose reads "./..." from the repository, "/..." as it is
    assert posixpath.isabs(target)
    for f in files:
        in_container = posixpath.normpath(posixpath.join(WORKDIR, f))
        assert posixpath.dirname(in_container) == posixpath.normpath(target), (f, target)
        # `cabbage up` runs in the repository and reads the same value on the host
        on_host = posixpath.normpath(posixpath.join(".", f))
        assert posixpath.dirname(on_host) == posixpath.normpath(source), (f, source)
