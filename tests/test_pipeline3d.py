"""The 3D pipeline (torch_artseg.pipeline3d) and ``artseg fit`` on a folder of point clouds.

One 2-link chain (surface points, noise 1 % of the size) is written as ``.npy`` frames and
run through the folder reader and the pipeline: the results contract (summary with a null
image size, ``joints.csv`` with ``z``, ``parts.csv``, ``labels/NNNN.npy``, overlays) must
hold, the chain must give 2 parts and its joint must lie within 2 % of the object's size.
The command line must dispatch such folders to the 3D pipeline and report bad input with
exit code 2 and one line.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from torch_artseg.cli import main
from torch_artseg.data.synthetic3d import chain_2link_cloud
from torch_artseg.io import InputError, validate_summary
from torch_artseg.io.pointclouds import open_point_clouds, write_point_cloud_frames
from torch_artseg.pipeline3d import (
    PART_COLUMNS_3D,
    compare_point_cloud_to_ground_truth,
    run_point_cloud_sequence,
)
from torch_artseg.segmentation.tracker3d import Tracker3DOptions

FAST = Tracker3DOptions(max_points=1000)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    seq = chain_2link_cloud(frames=30, seed=101, n_points=1200)
    root = tmp_path_factory.mktemp("pc")
    write_point_cloud_frames(seq, root / "frames")
    calls = []
    res = run_point_cloud_sequence(open_point_clouds(root / "frames"), root / "out", options=FAST,
                                   progress=lambda i, n: calls.append((i, n)))
    return seq, root / "out", res, calls


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_summary_follows_the_contract(run):
    seq, out, res, calls = run
    s = json.loads((out / "summary.json").read_text())
    validate_summary(s, allow_null_image_size=True)
    assert s == res.summary
    assert s["image_size"] is None and s["frames"] == seq.n_frames and s["complete"] is True
    assert s["input"].endswith("frames") and s["points"] == seq.n_points
    assert s["one_sided"] is False  # a whole-surface cloud
    assert [p["id"] for p in s["parts"]] and all(p["id"] > 0 for p in s["parts"])
    for j in s["joints"]:
        assert len(j["position"]) == 3
    assert calls == [(i, seq.n_frames) for i in range(seq.n_frames)]
    with pytest.raises(ValueError, match="image_size"):
        validate_summary(s)  # null only where allowed


def test_chain_gives_two_parts_and_its_joint_within_two_percent(run):
    seq, out, _, _ = run
    cmp = compare_point_cloud_to_ground_truth(seq, out)
    assert cmp.true_parts == 2 and cmp.found_parts == 2 and len(cmp.split_frames) == 1
    matched = [m for m in cmp.joints if m.true_joint is not None]
    assert len(matched) == 1 and matched[0].frames >= 3
    assert matched[0].median_error <= 0.02 * seq.size, matched[0].median_error / seq.size
    assert cmp.label_accuracy_last >= 0.9


def test_csv_files_and_labels(run):
    seq, out, res, _ = run
    joints = _rows(out / "joints.csv")
    assert joints[0] == ["frame", "joint", "part_a", "part_b", "x", "y", "z"]
    est = {j["id"]: j["established_frame"] for j in res.summary["joints"]}
    for r in joints[1:]:
        assert int(r[0]) >= est[int(r[1])] and all(np.isfinite(float(v)) for v in r[4:])
    parts = _rows(out / "parts.csv")
    assert tuple(parts[0]) == PART_COLUMNS_3D
    frames = [int(r[0]) for r in parts[1:]]
    assert sorted(set(frames)) == list(range(seq.n_frames))
    q = np.array([[float(v) for v in r[5:9]] for r in parts[1:]])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)  # unit quaternions wxyz
    final_ids = {p["id"] for p in res.summary["parts"]}
    for t in range(seq.n_frames):
        lab = np.load(out / "labels" / f"{t:04d}.npy")
        assert lab.dtype == np.uint8 and lab.shape == (seq.n_points,)
        ids = {int(r[1]) for r in parts[1:] if int(r[0]) == t}
        assert set(np.unique(lab)) - {0} <= ids
    assert set(np.unique(np.load(out / "labels" / f"{seq.n_frames - 1:04d}.npy"))) - {0} == final_ids
    import cv2

    img = cv2.imread(str(out / "overlay" / "0000.png"))
    assert img is not None and img.shape == (360, 480, 3) and img.std() > 5


def test_a_bad_frame_keeps_the_finished_frames(tmp_path):
    seq = chain_2link_cloud(frames=3, seed=0, n_points=300)
    write_point_cloud_frames(seq, tmp_path / "f")
    np.save(tmp_path / "f" / "0003.npy", np.zeros((10, 3)))  # too few points
    with pytest.raises(InputError, match="0003.npy.*at least 32"):
        run_point_cloud_sequence(open_point_clouds(tmp_path / "f"), tmp_path / "o", options=FAST, overlay=False)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["frames"] == 3 and s["complete"] is False and "0003.npy" in s["error"]
    assert (tmp_path / "o" / "labels" / "0002.npy").is_file()
    assert not (tmp_path / "o" / "overlay" / "0000.png").exists()


def test_array_inputs_and_argument_errors(tmp_path):
    seq = chain_2link_cloud(frames=2, seed=0, n_points=200)
    res = run_point_cloud_sequence(seq, tmp_path / "a", options=FAST, overlay=False)
    assert res.summary["frames"] == 2
    res = run_point_cloud_sequence([seq.points[0], seq.points[1][:150]], tmp_path / "b", options=FAST,
                                   overlay=False)
    assert res.summary["points"] == 150
    with pytest.raises(ValueError, match=r"\(T, N, 3\)"):
        run_point_cloud_sequence(np.zeros((2, 5, 2)), tmp_path / "c")
    with pytest.raises(TypeError, match="Tracker3DOptions"):
        run_point_cloud_sequence(seq, tmp_path / "d", options=object())
    with pytest.raises(InputError, match="no point clouds"):
        run_point_cloud_sequence([], tmp_path / "e")
    with pytest.raises(InputError, match="NaN"):
        run_point_cloud_sequence([np.full((40, 3), np.nan)], tmp_path / "f")


def test_cli_dispatches_point_cloud_folders(tmp_path, capsys):
    seq = chain_2link_cloud(frames=3, seed=0, n_points=300)
    write_point_cloud_frames(seq, tmp_path / "pc", fmt="ply")
    code = main(["fit", str(tmp_path / "pc"), "--out", str(tmp_path / "out"), "--quiet", "--iterations", "2"])
    assert code == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["image_size"] is None and s["frames"] == 3
    assert _rows(tmp_path / "out" / "joints.csv")[0][-1] == "z"
    assert (tmp_path / "out" / "labels" / "0000.npy").is_file()
    # bad input: exit code 2, one line on stderr
    (tmp_path / "pc" / "0000.ply").unlink()
    np.save(tmp_path / "pc" / "0000.npy", np.zeros((4, 2)))  # the first frame: wrong shape
    capsys.readouterr()
    code = main(["fit", str(tmp_path / "pc"), "--out", str(tmp_path / "out2"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("artseg: error:") and "(N, 3)" in err[0]
    code = main(["fit", str(tmp_path / "pc"), "--out", str(tmp_path / "out3"), "--masks", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--masks" in err[0]
