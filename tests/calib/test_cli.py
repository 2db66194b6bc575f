"""`cabbage calib ...` end to end: files in, files out, exit 2 with a clear message on bad input."""

from __future__ import annotations

import re
import shutil

import cv2
import numpy as np
import pytest

from services.calib.pcd import write_pcd
from services.fusion.calib_io import (
    LIDAR_TO_OPTICAL,
    CameraInfo,
    Extrinsic,
    read_camera_info,
    read_extrinsic,
    write_camera_info,
    write_extrinsic,
)
from shared.cli import main
from tests.calib.test_intrinsics import OPENCV_DATA, SAMPLES

CAM = CameraInfo(200, 100, np.array([[100.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]]), np.zeros(5))


def test_intrinsics_cli_on_opencv_samples(tmp_path, capsys):
    if not all((OPENCV_DATA / n).exists() for n in SAMPLES):
        pytest.skip("OpenCV sample images not installed: apt-get install -y opencv-doc")
    for n in SAMPLES:
        shutil.copyfile(OPENCV_DATA / n, tmp_path / n)
    out = tmp_path / "left.yaml"
    rc = main(["calib", "intrinsics", "--images", str(tmp_path), "--board", "9x6", "--square", "0.025",
               "--out", str(out), "--camera-name", "left"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "13 of 13 views used" in text and "left02.jpg: RMS" in text
    ci = read_camera_info(out)
    assert abs(ci.fx - 535.9) < 1.0 and abs(ci.cx - 342.3) < 1.0 and abs(ci.cy - 235.6) < 1.0


def test_intrinsics_cli_folder_without_views(tmp_path, capsys):
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((48, 64), 128, np.uint8))
    rc = main(["calib", "intrinsics", "--images", str(tmp_path), "--out", str(tmp_path / "c.yaml")])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(tmp_path) in err and "0 usable view" in err and "blank.png: board not found" in err
    assert not (tmp_path / "c.yaml").exists()


def test_extrinsics_cli_missing_cloud_and_singular_guess(tmp_path, capsys):
    write_camera_info(tmp_path / "camera.yaml", CAM)
    write_extrinsic(tmp_path / "init.yaml", Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3)))
    cv2.imwrite(str(tmp_path / "image.png"), np.zeros((100, 200, 3), np.uint8))
    base = ["calib", "extrinsics", "--image", str(tmp_path / "image.png"), "--camera", str(tmp_path / "camera.yaml"),
            "--out", str(tmp_path / "out.yaml")]
    assert main(base + ["--cloud", str(tmp_path / "nope.pcd"), "--init", str(tmp_path / "init.yaml")]) == 2
    assert "nope.pcd: no such file" in capsys.readouterr().err
    (tmp_path / "singular.yaml").write_text("rotation: [[1, 0, 0], [0, 1, 0], [0, 0, 0]]\ntranslation: [0, 0, 0]\n")
    write_pcd(tmp_path / "c.pcd", np.ones((10, 3)))
    assert main(base + ["--cloud", str(tmp_path / "c.pcd"), "--init", str(tmp_path / "singular.yaml")]) == 2
    err = capsys.readouterr().err
    assert "singular.yaml" in err and "not orthonormal" in err
    assert not (tmp_path / "out.yaml").exists()


def test_check_cli_from_files(tmp_path, capsys):
    write_camera_info(tmp_path / "camera.yaml", CAM)
    write_extrinsic(tmp_path / "ext.yaml", Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3)))
    cv2.imwrite(str(tmp_path / "image.png"), np.full((100, 200, 3), 40, np.uint8))
    write_pcd(tmp_path / "c.pcd", np.array([[2.0, 0.0, 0.0], [3.0, 0.5, 0.2]]))
    rc = main(["calib", "check", "--cloud", str(tmp_path / "c.pcd"), "--image", str(tmp_path / "image.png"),
               "--camera", str(tmp_path / "camera.yaml"), "--extrinsic", str(tmp_path / "ext.yaml"),
               "--out", str(tmp_path / "check.png")])
    assert rc == 0 and "wrote" in capsys.readouterr().out
    img = cv2.imread(str(tmp_path / "check.png"))
    assert img.shape == (100, 200, 3) and np.abs(img[50, 100].astype(int) - 40).max() > 30


@pytest.mark.slow
def test_extrinsics_cli_on_simulator_data(tmp_path, capsys):
    assert main(["calib", "simdata", "--out", str(tmp_path), "--seconds", "10"]) == 0
    rc = main(["calib", "extrinsics", "--cloud", str(tmp_path / "cloud.pcd"), "--image", str(tmp_path / "image.png"),
               "--camera", str(tmp_path / "camera.yaml"), "--init", str(tmp_path / "init.yaml"),
               "--truth", str(tmp_path / "truth.yaml"), "--out", str(tmp_path / "ext.yaml"),
               "--check", str(tmp_path / "check.png")])
    assert rc == 0, capsys.readouterr()
    from services.calib.extrinsics import rotation_angle_deg

    est, truth = read_extrinsic(tmp_path / "ext.yaml"), read_extrinsic(tmp_path / "truth.yaml")
    assert rotation_angle_deg(est.R @ truth.R.T) < 0.2
    assert np.linalg.norm(est.t - truth.t) < 0.02
    assert (tmp_path / "check.png").exists()


def test_init_from_tape_measure_matches_the_simulated_rig(tmp_path, capsys):
    """The rig the simulator builds from its mounting offsets and angles is what `calib init` writes."""
    from services.sim.config import RigConfig
    from services.sim.geometry import extrinsic_from_rig

    rig = RigConfig()
    out = tmp_path / "init.yaml"
    rc = main(["calib", "init", "--offset", *map(str, rig.camera_in_lidar_m), "--rpy", *map(str, rig.camera_rpy_deg),
               "--out", str(out)])
    assert rc == 0
    got, want = read_extrinsic(out), extrinsic_from_rig(rig)
    np.testing.assert_allclose(got.R, want.R, atol=1e-12)
    np.testing.assert_allclose(got.t, want.t, atol=1e-12)
    np.testing.assert_allclose(got.camera_centre_lidar, rig.camera_in_lidar_m, atol=1e-12)


def _board_scene(tmp_path):
    """A 0.4 m board 2 m ahead of a wall at 4 m, and the camera's image of it (a bright square)."""
    rng = np.random.default_rng(0)
    a = np.radians(rng.uniform(-12, 12, (100_000, 2)))
    d = np.stack([np.ones(len(a)), np.tan(a[:, 0]), np.tan(a[:, 1])], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit = (2.0 / d[:, 0])[:, None] * d
    on = (np.abs(hit[:, 1]) < 0.2) & (np.abs(hit[:, 2]) < 0.2)
    write_pcd(tmp_path / "c.pcd", np.where(on[:, None], hit, (4.0 / d[:, 0])[:, None] * d))
    img = np.full((240, 320), 60, np.uint8)
    img[80:160, 120:200] = 200
    cv2.imwrite(str(tmp_path / "image.png"), img)
    write_camera_info(tmp_path / "camera.yaml",
                      CameraInfo(320, 240, np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]]), np.zeros(5)))
    write_extrinsic(tmp_path / "init.yaml", Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3)))


def test_extrinsics_cli_refuses_to_write_a_low_confidence_result(tmp_path, capsys):
    _board_scene(tmp_path)
    args = ["calib", "extrinsics", "--cloud", str(tmp_path / "c.pcd"), "--image", str(tmp_path / "image.png"),
            "--camera", str(tmp_path / "camera.yaml"), "--init", str(tmp_path / "init.yaml"),
            "--out", str(tmp_path / "ext.yaml")]
    assert main([*args, "--min-confidence", "0.999"]) == 3
    assert "below --min-confidence" in capsys.readouterr().err
    assert not (tmp_path / "ext.yaml").exists()
    # A board at one depth: confident (every edge point on an edge) but translation trades off
    # against rotation; the restarts that fit as well lie 0.37 deg / 1.3 cm apart, so by default
    # nothing is written, though the initial guess was exact
    assert main(args) == 3
    assert "not pin the extrinsic down" in capsys.readouterr().err
    assert not (tmp_path / "ext.yaml").exists()
    assert main([*args, "--max-spread-deg", "2", "--max-spread-cm", "10"]) == 0
    assert (tmp_path / "ext.yaml").exists()


def _check_files(tmp_path, image_shape=(100, 200, 3)):
    write_camera_info(tmp_path / "camera.yaml", CAM)
    write_extrinsic(tmp_path / "ext.yaml", Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3)))
    cv2.imwrite(str(tmp_path / "image.png"), np.full(image_shape, 40, np.uint8))
    write_pcd(tmp_path / "c.pcd", np.array([[2.0, 0.0, 0.0], [3.0, 0.5, 0.2]]))
    return ["calib", "check", "--cloud", str(tmp_path / "c.pcd"), "--image", str(tmp_path / "image.png"),
            "--camera", str(tmp_path / "camera.yaml"), "--extrinsic", str(tmp_path / "ext.yaml")]


@pytest.mark.parametrize("extra, reason", [
    (["--out", "{tmp}/check.xyz"], "--out: {tmp}/check.xyz: OpenCV has no writer for that extension"),
    (["--out", "{tmp}"], "--out: {tmp} is a folder"),
    (["--scale", "0"], "--scale: 0: the output's size factor must be a number > 0"),
    (["--scale", "nan"], "--scale: nan"),
    (["--radius", "-1"], "radius: the dot radius is -1 px"),
    (["--quality", "101"], "--quality: 101"),
    (["--scale", "1e-6"], "--scale: 1e-06: the 200x100 image would be 0x0"),
    (["--scale", "1e6"], "--scale: 1e+06: the 200x100 image would be 200000000x100000000"),
])
def test_check_cli_bad_options_are_named(tmp_path, capsys, extra, reason):
    args = _check_files(tmp_path) + [a.format(tmp=tmp_path) for a in extra]
    if "--out" not in extra:
        args += ["--out", str(tmp_path / "check.png")]
    assert main(args) == 2
    assert reason.format(tmp=tmp_path) in capsys.readouterr().err
    assert not (tmp_path / "check.png").exists()


def test_check_cli_refuses_an_inverted_or_millimetre_extrinsic_and_one_that_shows_no_point(tmp_path, capsys):
    """Fusion refuses both files at start; the overlay meant to check them drew nothing and said
    'wrote (2 points)', exit 0. And an extrinsic that puts every point out of view is exit 3."""
    args = _check_files(tmp_path) + ["--out", str(tmp_path / "check.png")]
    good = Extrinsic(LIDAR_TO_OPTICAL, np.zeros(3))
    write_extrinsic(tmp_path / "ext.yaml", good.inverse())
    assert main(args) == 2
    assert "it says T_lidar_camera" in capsys.readouterr().err
    write_extrinsic(tmp_path / "ext.yaml", Extrinsic(LIDAR_TO_OPTICAL, np.array([0.0, 70.0, 20.0])))
    assert main(args) == 2
    assert "m long: it is in metres" in capsys.readouterr().err
    write_extrinsic(tmp_path / "ext.yaml", Extrinsic(LIDAR_TO_OPTICAL @ _rot_z_deg(180), np.zeros(3)))  # looks back
    assert main(args) == 3
    out = capsys.readouterr()
    assert "(0 of 2 points in view)" in out.out and "no point lands in the image" in out.err
    write_extrinsic(tmp_path / "ext.yaml", good)
    assert main(args) == 0 and "(2 of 2 points in view)" in capsys.readouterr().out


def _rot_z_deg(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_a_npy_cloud_of_strings_is_named(tmp_path, capsys):
    np.save(tmp_path / "c.npy", np.array([["a", "b", "c"]] * 5))
    args = _check_files(tmp_path) + ["--out", str(tmp_path / "check.png")]
    args[args.index("--cloud") + 1] = str(tmp_path / "c.npy")
    assert main(args) == 2
    assert "c.npy: array of <U1, expected real numbers" in capsys.readouterr().err


def test_check_cli_refuses_an_image_of_another_size_than_the_camera(tmp_path, capsys):
    args = _check_files(tmp_path, image_shape=(50, 100, 3)) + ["--out", str(tmp_path / "check.png")]
    assert main(args) == 2
    assert "image is 100x50, camera_info says 200x100" in capsys.readouterr().err


def test_check_cli_makes_the_output_folder(tmp_path, capsys):
    out = tmp_path / "new" / "sub" / "check.jpg"
    assert main(_check_files(tmp_path) + ["--out", str(out), "--quality", "50"]) == 0
    assert cv2.imread(str(out)).shape == (100, 200, 3)


def test_extrinsics_cli_refuses_unwritable_outputs_before_calibrating(tmp_path, capsys):
    _board_scene(tmp_path)
    base = ["calib", "extrinsics", "--cloud", str(tmp_path / "c.pcd"), "--image", str(tmp_path / "image.png"),
            "--camera", str(tmp_path / "camera.yaml"), "--init", str(tmp_path / "init.yaml")]
    for extra, reason in ((["--check", str(tmp_path / "o.xyz"), "--out", str(tmp_path / "e.yaml")], "--check: "),
                          (["--out", str(tmp_path)], "--out: "),
                          (["--report", str(tmp_path), "--out", str(tmp_path / "e.yaml")], "--report: ")):
        assert main([*base, *extra]) == 2
        err = capsys.readouterr()
        assert reason in err.err and "edge points" not in err.out  # refused before the calibration ran
        assert not (tmp_path / "e.yaml").exists()


def test_extrinsics_cli_writes_check_and_report_into_new_folders(tmp_path, capsys):
    import json

    _board_scene(tmp_path)
    rc = main(["calib", "extrinsics", "--cloud", str(tmp_path / "c.pcd"), "--image", str(tmp_path / "image.png"),
               "--camera", str(tmp_path / "camera.yaml"), "--init", str(tmp_path / "init.yaml"),
               "--out", str(tmp_path / "a" / "ext.yaml"), "--check", str(tmp_path / "b" / "check.png"),
               "--report", str(tmp_path / "c" / "report.json"), "--max-spread-deg", "2", "--max-spread-cm", "10"])
    assert rc == 0, capsys.readouterr()
    assert cv2.imread(str(tmp_path / "b" / "check.png")).shape == (240, 320, 3)
    assert json.loads((tmp_path / "c" / "report.json").read_text())["inlier_fraction"] > 0.5


def test_intrinsics_cli_out_a_folder_is_refused_before_reading_views(tmp_path, capsys):
    assert main(["calib", "intrinsics", "--images", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert f"--out: {tmp_path} is a folder" in capsys.readouterr().err


def test_intrinsics_views_that_disagree_are_refused_and_few_views_are_warned_of(tmp_path, capsys):
    """Views no one camera could have taken (a board that is not flat, a wobbling rolling shutter:
    here a wave of 4 px laid over half of them) gave a camera_info all the same, exit 0."""
    from services.calib.intrinsics import Board
    from tests.calib.boards import view_set

    board = Board(8, 6, 0.03)
    views = view_set(board)
    h, w = views[0].shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    wave_x, wave_y = xx + 4 * np.sin(yy / 23), yy + 4 * np.sin(xx / 31)
    views[1::2] = [cv2.remap(im, wave_x, wave_y, cv2.INTER_LINEAR, borderValue=235) for im in views[1::2]]
    for i, im in enumerate(views):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), im)
    out = tmp_path / "c.yaml"
    rc = main(["calib", "intrinsics", "--images", str(tmp_path), "--out", str(out)])
    text = capsys.readouterr()
    assert rc == 3, text.out + text.err
    assert "is above --max-rms 1; " in text.err and f"{out} not written" in text.err and not out.exists(), text.err
    # the same views at a higher bar pass, with the warning of few views
    assert main(["calib", "intrinsics", "--images", str(tmp_path), "--out", str(out), "--max-rms", "50"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"warning: only [5-8] views used: 10 or more", err) and out.exists(), err  # the waves lose some
