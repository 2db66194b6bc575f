"""Dataset writer (read back with the detector's loader), ranging-bench truth, the CLI."""

import json
from pathlib import Path

import numpy as np
import pytest

from services.sim.dataset import generate_dataset
from services.sim.errors import TargetFileError
from services.sim.geometry import project
from services.sim.ranging import DEFAULT_CSV, RangingBench, load_targets

CSV = Path(__file__).resolve().parents[3] / "shared" / "reference" / "fusion_20_targets.csv"


def test_dataset_is_yolo_and_matches_its_truth(tmp_path):
    from services.detector.data import label_path_for, load_data_yaml, read_label_file

    summary = generate_dataset(tmp_path, n=5, seed=1, imgsz=320, frames_per_scene=2, split=(0.6, 0.2, 0.2))
    spec = load_data_yaml(tmp_path / "data.yaml")
    assert spec.names == ("cabbage",)
    images = sorted((tmp_path / "images").rglob("*.jpg"))
    assert len(images) == 5 == sum(summary.images.values())
    n_boxes = 0
    for img in images:
        lab = read_label_file(label_path_for(img), nc=1)
        truth = json.loads((tmp_path / "truth" / img.parent.name / f"{img.stem}.json").read_text())
        assert truth["width"] == 320
        assert len(lab) == sum(p["labelled"] for p in truth["plants"])
        # Truth points are in this image's pixels: the box-centre ray hit projects to the box centre.
        from services.sim.config import CameraIntrinsics

        K = CameraIntrinsics(**truth["intrinsics"])
        for p in truth["plants"]:
            if p["ray_hit_cam"] is not None:
                x0, y0, x1, y1 = p["box"]
                np.testing.assert_allclose(project(np.array(p["ray_hit_cam"]), K), [(x0 + x1) / 2, (y0 + y1) / 2],
                                           atol=0.02)
        n_boxes += len(lab)
    assert n_boxes == sum(sum(c.values()) for c in summary.boxes.values())
    assert json.loads((tmp_path / "summary.json").read_text())["images"] == dict(summary.images)


def test_dataset_stage_classes(tmp_path):
    from services.detector.data import load_data_yaml

    generate_dataset(tmp_path, n=2, seed=2, imgsz=256, stage_classes=True, frames_per_scene=2)
    assert load_data_yaml(tmp_path / "data.yaml").names == ("seedling", "rosette", "heading", "harvest")
    for lab in (tmp_path / "labels").rglob("*.txt"):
        for line in lab.read_text().split("\n"):
            if line:
                assert int(line.split()[0]) in range(4)


def test_dataset_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="split"):
        generate_dataset(tmp_path, n=1, split=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="n=0"):
        generate_dataset(tmp_path, n=0)


def test_target_table_is_read_and_bad_files_are_named(tmp_path):
    targets = load_targets(CSV)
    assert len(targets) == 20 and targets[0].centre_lidar == pytest.approx([1.0, -0.045, 0.075])
    bad = tmp_path / "t.csv"
    bad.write_text("id,x\n1,2\n")
    with pytest.raises(TargetFileError, match="t.csv"):
        load_targets(bad)
    with pytest.raises(TargetFileError, match="cannot read"):
        load_targets(tmp_path / "missing.csv")
    assert DEFAULT_CSV.name == CSV.name


@pytest.mark.parametrize("i", [0, 19])
def test_ranging_truth_is_on_the_target_and_on_the_box_centre_ray(i):
    bench = RangingBench.from_csv(CSV)
    tr = bench.truth(i)
    sim = bench.sim(i)
    es = sim.scene.ell
    # The target sits at the table's coordinate.
    centre_l = sim.kin.lidar_pose(0.0).to_sensor(es.centre[0])
    np.testing.assert_allclose(centre_l, bench.targets[i].centre_lidar, atol=1e-9)
    # The truth point is on the target's surface ...
    p_w = sim.kin.lidar_pose(0.0).to_world(tr.point_lidar)
    u = np.linalg.solve(es.A[0], p_w - es.centre[0])
    assert np.linalg.norm(u) == pytest.approx(1.0, abs=1e-9)
    # ... on the camera's side of it, and it projects onto the box centre.
    assert np.linalg.norm(tr.point_cam) < np.linalg.norm(sim.extrinsic.apply(centre_l))
    np.testing.assert_allclose(project(tr.point_cam, sim.renderer.K), tr.centre_uv, atol=1e-6)
    # A tenth of a second of Mid-40 points holds returns from the target near the truth range.
    xyz, _ = bench.cloud(i, 0.1)
    d = tr.point_lidar / tr.range_m
    near = (xyz @ d) / np.linalg.norm(xyz, axis=1) > np.cos(np.radians(1.0))
    assert near.sum() >= 5
    assert abs(np.linalg.norm(xyz[near], axis=1).mean() - tr.range_m) < 0.03


def test_cli_render_writes_a_preview(tmp_path):
    from shared.cli import main

    out = tmp_path / "p.jpg"
    assert main(["sim", "render", "--out", str(out), "--scale", "0.25", "--cloud", "0.02", "--length", "5", "--t", "0.5"]) == 0
    import cv2

    img = cv2.imread(str(out))
    assert img.shape == (310, 406, 3)


def test_green_blob_yardstick_finds_an_isolated_plant_and_misses_merged_ones():
    import cv2

    from services.sim.bench import _iou, green_blob_boxes

    img = np.full((200, 300, 3), (60, 90, 120), np.uint8)  # soil
    cv2.circle(img, (60, 60), 25, (70, 160, 90), -1)  # a lone plant
    cv2.circle(img, (180, 120), 30, (70, 160, 90), -1)  # two touching plants: one blob
    cv2.circle(img, (235, 120), 30, (70, 160, 90), -1)
    found = green_blob_boxes(img)
    truth = np.array([[35, 35, 86, 86], [150, 90, 211, 151], [205, 90, 266, 151]], float)
    m = _iou(found, truth)
    assert len(found) == 2 and m[:, 0].max() > 0.9
    merged = found[np.argmin(m[:, 0])]
    assert merged[0] <= 151 and merged[2] >= 265  # one box over both touching plants


def test_same_seed_same_dataset(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    generate_dataset(a, n=2, seed=7, imgsz=200, frames_per_scene=2)
    generate_dataset(b, n=2, seed=7, imgsz=200, frames_per_scene=2)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != "data.yaml")
    assert len(files) >= 7
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_a_field_too_long_for_its_grid_is_a_named_config_error():
    from services.sim.camera import parse_sim_url
    from services.sim.config import SimConfig
    from services.sim.errors import SimConfigError

    # pydantic wraps the validator's error; through a URL it comes back as our own named error.
    with pytest.raises(ValueError, match="soil_texture_mm"):
        SimConfig.model_validate({"field": {"length_m": 150.0, "soil_texture_mm": 2.5}})
    with pytest.raises(SimConfigError, match="soil_texture_mm"):
        parse_sim_url("sim://field?length=150")
