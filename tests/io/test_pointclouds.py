"""Reading and writing point-cloud folders (torch_artseg.io.pointclouds)."""

from __future__ import annotations

import numpy as np
import pytest

from torch_artseg.io import InputError
from torch_artseg.io.pointclouds import (
    is_pointcloud_folder,
    list_pointcloud_files,
    open_point_clouds,
    read_point_cloud,
    write_point_cloud,
    write_point_cloud_frames,
)


def _cloud(n=50, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3))


def test_npy_round_trip_exact(tmp_path):
    pts = _cloud()
    write_point_cloud(tmp_path / "a.npy", pts)
    got = read_point_cloud(tmp_path / "a.npy")
    assert got.dtype == np.float64 and got.shape == (50, 3)
    np.testing.assert_array_equal(got, pts)


def test_ply_round_trip_exact_binary_and_labels(tmp_path):
    pts = _cloud(seed=1)
    write_point_cloud(tmp_path / "a.ply", pts, labels=np.arange(50) % 3)
    got = read_point_cloud(tmp_path / "a.ply")
    np.testing.assert_array_equal(got, pts)  # float64 properties: exact
    from plyfile import PlyData

    assert list(PlyData.read(str(tmp_path / "a.ply"))["vertex"]["label"][:4]) == [0, 1, 2, 0]


def test_ascii_ply_with_faces_and_float32(tmp_path):
    text = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0 255\n1 0 0 0\n0 1.5 -2 7\n3 0 1 2\n"
    )
    (tmp_path / "m.ply").write_text(text)
    got = read_point_cloud(tmp_path / "m.ply")
    np.testing.assert_allclose(got, [[0, 0, 0], [1, 0, 0], [0, 1.5, -2]])


def test_integer_npy_is_accepted_as_float(tmp_path):
    np.save(tmp_path / "i.npy", np.arange(12, dtype=np.int32).reshape(4, 3))
    got = read_point_cloud(tmp_path / "i.npy")
    assert got.dtype == np.float64 and got[3, 2] == 11.0


def test_folder_sorted_naturally_and_lazy(tmp_path):
    for i in (10, 2, 1):
        np.save(tmp_path / f"f{i}.npy", np.full((5, 3), float(i)))
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / ".hidden.npy").write_bytes(b"junk")
    assert [p.name for p in list_pointcloud_files(tmp_path)] == ["f1.npy", "f2.npy", "f10.npy"]
    src = open_point_clouds(tmp_path)
    assert len(src) == 3 and src.names == ["f1.npy", "f2.npy", "f10.npy"] and src.image_size is None
    assert [int(c[0, 0]) for _, c in src] == [1, 2, 10]
    assert int(src[-1][0, 0]) == 10
    assert is_pointcloud_folder(tmp_path)


def test_write_frames_from_array(tmp_path):
    paths = write_point_cloud_frames(np.stack([_cloud(20, s) for s in range(3)]), tmp_path / "seq", fmt="ply")
    assert [p.name for p in paths] == ["0000.ply", "0001.ply", "0002.ply"]
    src = open_point_clouds(tmp_path / "seq")
    np.testing.assert_array_equal(src[1], _cloud(20, 1))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda d: None, "holds no point clouds"),
        (lambda d: np.save(d / "0.npy", np.zeros((5, 2))), r"shape \(N, 3\)"),
        (lambda d: np.save(d / "0.npy", np.zeros((0, 3))), "empty"),
        (lambda d: np.save(d / "0.npy", np.array([[0.0, np.nan, 1.0]] * 4)), "NaN"),
        (lambda d: (d / "0.npy").write_bytes(b"not a numpy file"), r"not a NumPy \.npy file"),
        (lambda d: (d / "0.npy").write_bytes(b"\x93NUMPY\x01\x00trunc"), "cannot read"),
        (lambda d: np.savez(d / "0.npz", np.zeros((4, 3))) or (d / "0.npz").rename(d / "0.npy"),
         "single .npy array"),
        (lambda d: (d / "0.ply").write_bytes(b"ply\ngarbage"), "PLY"),
        (lambda d: np.save(d / "0.npy", np.array(["a", "b", "c"] * 2).reshape(2, 3)), "real numbers"),
    ],
)
def test_bad_inputs_raise_input_error_naming_the_problem(tmp_path, make, match):
    make(tmp_path)
    with pytest.raises(InputError, match=match):
        open_point_clouds(tmp_path)


def test_ply_without_xyz_and_missing_paths(tmp_path):
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(InputError, match=r"lack the properties \['y', 'z'\]"):
        read_point_cloud(tmp_path / "a.ply")
    with pytest.raises(InputError, match="does not exist"):
        open_point_clouds(tmp_path / "nope")
    with pytest.raises(InputError, match="unsupported"):
        read_point_cloud(tmp_path / "x.txt")
    assert not is_pointcloud_folder(tmp_path / "nope")


def test_bad_later_frame_raises_when_reached(tmp_path):
    np.save(tmp_path / "0.npy", _cloud())
    np.save(tmp_path / "1.npy", np.zeros((3, 4)))
    src = open_point_clouds(tmp_path)  # the first frame is fine
    it = iter(src)
    next(it)
    with pytest.raises(InputError, match="1.npy"):
        next(it)


def test_write_rejects_bad_clouds(tmp_path):
    with pytest.raises(ValueError, match="ending in"):
        write_point_cloud(tmp_path / "a.txt", _cloud())
    with pytest.raises(ValueError, match="NaN"):
        write_point_cloud(tmp_path / "a.npy", np.full((3, 3), np.inf))


def test_results_writer_point_cloud_mode(tmp_path):
    from torch_artseg.io import ResultsWriter, validate_summary

    w = ResultsWriter(tmp_path, image_size=None, joint_dim=3, labels_format="npy")
    w.write_frame(0, labels=np.array([0, 1, 2], np.uint8), overlay=None)
    assert np.load(tmp_path / "labels" / "0000.npy").tolist() == [0, 1, 2]
    w.write_frame(1, labels=np.zeros(5, np.uint8), overlay=np.zeros((20, 30, 3), np.uint8))
    assert (tmp_path / "overlay" / "0001.png").is_file()
    w.add_joint_rows([{"frame": 0, "joint": 1, "part_a": 1, "part_b": 2, "x": 0.5, "y": 1.0, "z": -2.0}])
    assert (tmp_path / "joints.csv").read_text().splitlines() == ["frame,joint,part_a,part_b,x,y,z",
                                                                   "0,1,1,2,0.5,1,-2"]
    summary = {"version": 1, "frames": 2, "image_size": None, "parts": [], "splits": [], "joints": [],
               "timing": {"seconds": 0.0, "frames_per_second": 0.0}}
    w.write_summary(summary)
    validate_summary(summary, allow_null_image_size=True)
    with pytest.raises(ValueError, match="image_size"):
        validate_summary(summary)
    with pytest.raises(ValueError, match=r"\(N,\)"):
        w.write_frame(2, labels=np.zeros((2, 2), np.uint8), overlay=None)
    with pytest.raises(ValueError, match="labels_format"):
        ResultsWriter(tmp_path / "x", image_size=None)
    # a new writer cleans the old .npy labels
    ResultsWriter(tmp_path, image_size=None, joint_dim=3, labels_format="npy")
    assert not (tmp_path / "labels" / "0000.npy").exists()
