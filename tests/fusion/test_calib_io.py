"""camera_info and extrinsic YAML: ROS layout, round trips, and clear errors."""

import numpy as np
import pytest
import yaml

from services.fusion.calib_io import (
    LIDAR_TO_OPTICAL,
    CalibrationError,
    CameraInfo,
    Extrinsic,
    camera_info_from_yaml,
    camera_info_to_yaml,
    extrinsic_from_yaml,
    read_camera_info,
    read_extrinsic,
    rotation_from_rpy,
    write_camera_info,
    write_extrinsic,
)

# What ROS camera_calibration writes (yaml-cpp emitter): keys in this order, flow-style data.
ROS_TEXT = """image_width: 1624
image_height: 1240
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [1778.5, 0, 811.25, 0, 1777.75, 619.5, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.0912, 0.1234, 0.0005, -0.0003, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [1778.5, 0, 811.25, 0, 0, 1777.75, 619.5, 0, 0, 0, 1, 0]
"""


def test_reads_ros_file_and_writes_it_back_byte_for_byte():
    ci = camera_info_from_yaml(ROS_TEXT, "ros.yaml")
    assert (ci.width, ci.height, ci.camera_name) == (1624, 1240, "narrow_stereo")
    assert ci.fx == 1778.5 and ci.fy == 1777.75 and ci.cx == 811.25 and ci.cy == 619.5
    np.testing.assert_array_equal(ci.D, [-0.0912, 0.1234, 0.0005, -0.0003, 0])
    assert camera_info_to_yaml(ci) == ROS_TEXT


def test_round_trip_keeps_every_value(tmp_path):
    rng = np.random.default_rng(3)
    K = np.array([[1700 + rng.random(), 0, 800 + rng.random()], [0, 1701 + rng.random(), 600 + rng.random()], [0, 0, 1]])
    ci = CameraInfo(640, 480, K, rng.normal(0, 0.01, 5), camera_name="cam 0: left")
    path = tmp_path / "sub" / "camera.yaml"
    write_camera_info(path, ci)
    back = read_camera_info(path)
    for a, b in ((ci.K, back.K), (ci.D, back.D), (ci.R, back.R), (ci.P, back.P)):
        np.testing.assert_array_equal(a, b)
    assert back.camera_name == "cam 0: left"
    # key order is ROS's
    keys = list(yaml.safe_load(path.read_text()).keys())
    assert keys == ["image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
                    "distortion_coefficients", "rectification_matrix", "projection_matrix"]


def test_defaults_as_ros_reads_them():
    # old files carry no distortion_model (ROS assumes plumb_bob) and may lack camera_name
    text = "\n".join(line for line in ROS_TEXT.splitlines() if not line.startswith(("distortion_model", "camera_name")))
    ci = camera_info_from_yaml(text)
    assert ci.distortion_model == "plumb_bob" and ci.camera_name == "unknown"


@pytest.mark.parametrize(
    "edit, reason",
    [
        (lambda t: t.replace("image_width: 1624\n", ""), "missing key 'image_width'"),
        (lambda t: t.replace("rows: 3\n  cols: 4", "rows: 3\n  cols: 3", 1), "projection_matrix is 3x3"),
        (lambda t: t.replace("[1778.5, 0, 811.25, 0, 1777.75, 619.5, 0, 0, 1]", "[1778.5, 0, 811.25]"), "3 values"),
        (lambda t: t.replace("data: [1778.5, 0, 811.25, 0, 1777.75", "data: [-5, 0, 811.25, 0, 1777.75", 1), "focal"),
        (lambda t: t.replace("cols: 5", "cols: 3").replace("[-0.0912, 0.1234, 0.0005, -0.0003, 0]", "[-0.09, 0.1, 0]"),
         "wants 5"),
        (lambda t: "image_width: [", "not valid YAML"),
        (lambda t: "- just\n- a list\n", "not a mapping"),
    ],
)
def test_bad_camera_info_names_file_and_reason(edit, reason):
    with pytest.raises(CalibrationError) as err:
        camera_info_from_yaml(edit(ROS_TEXT), "cam.yaml")
    assert err.value.source == "cam.yaml"
    assert reason in str(err.value)


def test_missing_file_is_a_calibration_error(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        read_camera_info(tmp_path / "nope.yaml")


def test_extrinsic_round_trip_and_forms(tmp_path):
    R = rotation_from_rpy(0.01, -0.02, 0.03) @ LIDAR_TO_OPTICAL
    ext = Extrinsic(R, [0.01, -0.07, 0.02])
    write_extrinsic(tmp_path / "ext.yaml", ext)
    back = read_extrinsic(tmp_path / "ext.yaml")
    np.testing.assert_array_equal(back.R, ext.R)
    np.testing.assert_array_equal(back.t, ext.t)
    # a single 4x4 matrix, nested lists, is the same transform
    text = yaml.safe_dump({"matrix": ext.matrix.tolist()})
    np.testing.assert_allclose(extrinsic_from_yaml(text).matrix, ext.matrix)
    # the camera centre in the LiDAR frame maps to the camera origin
    np.testing.assert_allclose(ext.R @ ext.camera_centre_lidar + ext.t, 0, atol=1e-12)


@pytest.mark.parametrize("name", ["cam0: front", "cam0 #left", "yes", "", "[cam]", "12", " lidar", "a\nb"])
def test_extrinsic_frame_names_read_back_as_written(tmp_path, name):
    # calib extrinsics copies the initial guess's frame names into its result: whatever they are,
    # fusion must read that file back
    write_extrinsic(tmp_path / "ext.yaml", Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3), name, name + "_l"))
    back = read_extrinsic(tmp_path / "ext.yaml")
    assert (back.parent_frame, back.child_frame) == (name, name + "_l")


@pytest.mark.parametrize(
    "doc, reason",
    [
        ({"rotation": (2 * np.eye(3)).tolist(), "translation": [0, 0, 0]}, "not orthonormal"),
        ({"rotation": np.diag([1.0, 1, -1]).tolist(), "translation": [0, 0, 0]}, "reflection"),
        ({"rotation": np.eye(3).tolist()}, "needs 'rotation' and 'translation'"),
        ({"rotation": np.eye(3).tolist(), "translation": [0, 0]}, "translation has 2 values"),
        ({"matrix": np.eye(4)[:, ::-1].tolist()}, "last row"),
        ({"rotation": [[float("nan")] * 3] * 3, "translation": [0, 0, 0]}, "non-finite"),
    ],
)
def test_bad_extrinsic_names_reason(doc, reason):
    with pytest.raises(CalibrationError) as err:
        extrinsic_from_yaml(yaml.safe_dump(doc), "ext.yaml")
    assert err.value.source == "ext.yaml" and reason in str(err.value)
