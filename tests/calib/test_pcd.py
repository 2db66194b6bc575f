"""Our PCD reader: ASCII and binary, PCL's layouts (extra fields, padding, COUNT > 1, NaN points),
and a named error for every defect."""

from __future__ import annotations

import numpy as np
import pytest

from services.calib.errors import PcdError
from services.calib.pcd import parse_pcd, read_pcd, write_pcd


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip(tmp_path, binary):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(500, 3)).astype(np.float32)
    inten = rng.uniform(0, 255, 500).astype(np.float32)
    path = tmp_path / "c.pcd"
    write_pcd(path, xyz, inten, binary=binary)
    cloud = read_pcd(path)
    np.testing.assert_array_equal(cloud.xyz, xyz)  # 9 significant digits round-trip float32 exactly
    np.testing.assert_array_equal(cloud.fields["intensity"], inten)


def _pcl_binary(points: np.ndarray) -> bytes:
    """A file laid out as PCL writes PointXYZRGB-like data: x y z, a padding field, rgb, a 2-count field."""
    rec = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (4,)),
                                       ("rgb", "<u4"), ("normal", "<f4", (2,))])
    rec["x"], rec["y"], rec["z"] = points.T
    rec["rgb"] = np.arange(len(points))
    rec["normal"] = 0.5
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z _ rgb normal\nSIZE 4 4 4 1 4 4\nTYPE F F F U U F\n"
            f"COUNT 1 1 1 4 1 2\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {len(points)}\nDATA binary\n").encode()
    return head + rec.tobytes()


def test_pcl_layout_with_padding_counts_and_nan():
    pts = np.array([[1, 2, 3], [np.nan, np.nan, np.nan], [4, 5, 6]], np.float32)
    cloud = parse_pcd(_pcl_binary(pts), "pcl.pcd")
    np.testing.assert_array_equal(cloud.xyz, pts[[0, 2]])
    np.testing.assert_array_equal(cloud.fields["rgb"], [0, 2])
    assert cloud.fields["normal"].shape == (2, 2)
    assert not any(k.startswith("_") for k in cloud.fields)


def test_ascii_with_comments_and_ints():
    text = (b"# comment\nVERSION .7\nFIELDS x y z label\nSIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 1\n"
            b"WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n0.5 1.5 -2 7\n3 4 5 9\n")
    cloud = parse_pcd(text)
    np.testing.assert_allclose(cloud.xyz, [[0.5, 1.5, -2], [3, 4, 5]])
    np.testing.assert_array_equal(cloud.fields["label"], [7, 9])


@pytest.mark.parametrize("raw, reason", [
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 3\nDATA binary\n" + b"\0" * 20, "holds 20 bytes"),
    (b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "no 'z' field"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n", "not supported"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n", "no DATA line"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "not a PCD type"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n", "need 6"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 x\n", "not numeric"),
    (b"HELLO 1\n", "unknown header line"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT a 1 1\nPOINTS 1\nDATA ascii\n1 2 3\n",
     "COUNT a 1 1: not whole numbers"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 four 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n",
     "SIZE 4 four 4: not whole numbers"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 2 1 1\nPOINTS 1\nDATA ascii\n1 1 2 3\n",
     "'x' has COUNT 2"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 0\nPOINTS 1\nDATA ascii\n1 2 3\n",
     "count >= 1"),
])
def test_defects_are_named(raw, reason):
    with pytest.raises(PcdError, match=reason) as info:
        parse_pcd(raw, "bad.pcd")
    assert info.value.source == "bad.pcd"


def test_missing_file(tmp_path):
    with pytest.raises(PcdError, match="cannot read"):
        read_pcd(tmp_path / "missing.pcd")
