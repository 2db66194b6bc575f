"""Intrinsics: OpenCV's own samples against OpenCV's published result, synthetic views of a known
camera, each rejection reason, coverage selection, and the camera_info YAML round trip."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from services.calib.errors import CalibInputError, NoUsableViews
from services.calib.intrinsics import (
    Board,
    CoverageSelector,
    calibrate,
    calibrate_folder,
    detect_view,
    list_images,
)
from services.fusion.calib_io import read_camera_info, write_camera_info
from tests.calib.boards import K_TRUE, centred_pose, render_board, view_set

OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples/data")
SAMPLES = [f"left{i:02d}.jpg" for i in range(1, 15) if i != 10]


def _sample_file(name: str, dest: Path) -> Path | None:
    """The sample as a plain file in ``dest`` (Debian may ship it gzipped)."""
    for src in (OPENCV_DATA / name, OPENCV_DATA / f"{name}.gz"):
        if src.exists():
            out = dest / name
            if src.suffix == ".gz":
                with gzip.open(src, "rb") as fi, open(out, "wb") as fo:
                    shutil.copyfileobj(fi, fo)
            else:
                shutil.copyfile(src, out)
            return out
    return None


@pytest.fixture(scope="module")
def opencv_samples(tmp_path_factory):
    dest = tmp_path_factory.mktemp("opencv_samples")
    files = [_sample_file(n, dest) for n in SAMPLES + ["left_intrinsics.yml"]]
    if any(f is None for f in files):
        pytest.skip("OpenCV sample images not installed: apt-get install -y opencv-doc "
                    f"(looked for left01..left14.jpg and left_intrinsics.yml in {OPENCV_DATA})")
    fs = cv2.FileStorage(str(dest / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    ref = {"K": fs.getNode("camera_matrix").mat(), "rms": fs.getNode("avg_reprojection_error").real()}
    fs.release()
    return dest, ref


def test_opencv_samples_match_opencv_result(opencv_samples, tmp_path):
    folder, ref = opencv_samples
    res = calibrate_folder(folder, Board(9, 6, 0.025), pattern="left*.jpg")
    assert len(res.accepted) == 13, res.rejected
    K, R = res.K, ref["K"]
    # OpenCV's published figures (issue 9): fx = fy ~ 535.9, cx ~ 342.3, cy ~ 235.6
    for got, want, name in ((K[0, 0], R[0, 0], "fx"), (K[1, 1], R[1, 1], "fy"), (K[0, 2], R[0, 2], "cx"),
                            (K[1, 2], R[1, 2], "cy")):
        assert abs(got - want) < 1.0, f"{name} {got:.3f} vs OpenCV's {want:.3f}"
    assert res.rms_px <= 0.45
    assert all(v.rms_px is not None and v.rms_px < 1.5 for v in res.accepted)
    # what the tool writes, ROS tools read: plain camera_info keys, plumb_bob, 5 coefficients
    path = tmp_path / "camera.yaml"
    write_camera_info(path, res.camera_info("left"))
    doc = yaml.safe_load(path.read_text())
    assert doc["distortion_model"] == "plumb_bob" and doc["distortion_coefficients"]["cols"] == 5
    assert doc["image_width"] == 640 and doc["image_height"] == 480 and doc["camera_name"] == "left"
    back = read_camera_info(path)
    np.testing.assert_array_equal(back.K, res.K)
    np.testing.assert_array_equal(back.D, res.D)


def test_synthetic_views_recover_the_camera():
    board = Board(8, 6, 0.03)
    reports = [detect_view(im, board, f"v{i}") for i, im in enumerate(view_set(board))]
    res = calibrate(reports, board)
    assert len(res.accepted) >= 6
    assert abs(res.K[0, 0] - K_TRUE[0, 0]) < 3.0 and abs(res.K[1, 1] - K_TRUE[1, 1]) < 3.0
    assert abs(res.K[0, 2] - K_TRUE[0, 2]) < 3.0 and abs(res.K[1, 2] - K_TRUE[1, 2]) < 3.0
    assert res.rms_px < 0.2


def test_each_rejection_reason():
    board = Board(8, 6, 0.03)
    good = render_board(board, *centred_pose(board, 0.45))
    assert detect_view(good, board, "good").accepted
    blank = np.full((480, 640), 128, np.uint8)
    rep = detect_view(blank, board, "blank")
    assert not rep.accepted and rep.reason.startswith("board not found")
    blurred = cv2.GaussianBlur(good, (0, 0), 2.5)
    rep = detect_view(blurred, board, "blurred")
    assert not rep.accepted and rep.reason.startswith("blurred"), rep.reason
    # the board pushed so that its outer corners sit a few pixels from the left edge
    edge = render_board(board, *centred_pose(board, 0.40, shift=(-0.094, 0.0)))
    rep = detect_view(edge, board, "edge")
    assert not rep.accepted and rep.reason.startswith("corners near the border"), rep.reason


def test_folder_without_usable_views_names_every_rejection(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), np.full((480, 640), 100 + i, np.uint8))
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(NoUsableViews) as info:
        calibrate_folder(tmp_path, Board(8, 6, 0.03))
    exc = info.value
    assert str(tmp_path) in str(exc) and "0 usable view" in str(exc)
    assert exc.rejected["broken.jpg"] == "not a readable image"
    assert exc.rejected["v0.png"].startswith("board not found")


def test_empty_and_missing_folders(tmp_path):
    with pytest.raises(NoUsableViews, match="no images"):
        calibrate_folder(tmp_path, Board(8, 6, 0.03))
    with pytest.raises(CalibInputError, match="no such folder"):
        calibrate_folder(tmp_path / "nope", Board(8, 6, 0.03))


@pytest.mark.parametrize("pattern", ["", "/x*.png", "../*.png", "a/../../*.png"])
def test_a_glob_outside_the_folder_is_refused(tmp_path, pattern):
    (tmp_path / "views").mkdir()
    cv2.imwrite(str(tmp_path / "outside.png"), np.zeros((8, 8), np.uint8))
    with pytest.raises(CalibInputError, match="inside the folder") as info:
        list_images(tmp_path / "views", pattern)
    assert info.value.source == "--glob"


def test_a_glob_into_a_subfolder_works(tmp_path):
    (tmp_path / "left").mkdir()
    cv2.imwrite(str(tmp_path / "left" / "a.png"), np.zeros((8, 8), np.uint8))
    assert list_images(tmp_path, "left/*.png") == [tmp_path / "left" / "a.png"]


def test_board_parse():
    b = Board.parse("8x6", 0.03)
    assert (b.cols, b.rows, b.square_m) == (8, 6, 0.03)
    assert b.object_points().shape == (48, 3)
    with pytest.raises(CalibInputError):
        Board.parse("eight by six", 0.03)
    with pytest.raises(CalibInputError):
        Board(6, 6, 0.03)


def test_coverage_selector_keeps_only_new_views():
    board = Board(8, 6, 0.03)
    sel = CoverageSelector(board)
    a = detect_view(render_board(board, *centred_pose(board, 0.45), seed=1), board, "a")
    a2 = detect_view(render_board(board, *centred_pose(board, 0.45), seed=2), board, "a again")
    b = detect_view(render_board(board, *centred_pose(board, 0.5, 0.4, 0.0, (0.05, 0.0))), board, "b")
    assert sel.offer(a)
    assert not sel.offer(a2)
    assert sel.offer(b)
    assert [v.name for v in sel.kept] == ["a", "b"] and sel.skipped == 1
    assert sel.coverage()["x"] > 0.05
