import csv
import json
import os

import cv2
import numpy as np
import pytest

from torch_artseg.io import ResultsWriter, atomic_write_text, validate_summary, write_csv, write_png

W, H = 32, 24


def good_summary():
    return {
        "version": 1,
        "frames": 3,
        "image_size": [W, H],
        "parts": [
            {"id": 2, "parent": 1, "created_frame": 1},
            {"id": 3, "parent": 1, "created_frame": 1},
        ],
        "splits": [{"frame": 1, "part": 1, "into": [2, 3]}],
        "joints": [{"id": 1, "parts": [2, 3], "established_frame": 2}],
        "timing": {"seconds": 0.5, "frames_per_second": 6.0},
    }


def part_row(frame, part):
    return {"frame": frame, "part": part, "cx": 10.5 + part, "cy": np.float32(4.25), "angle": 0.1, "rms": 0.3}


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_contract_layout(tmp_path):
    out = tmp_path / "run"
    w = ResultsWriter(out, image_size=(W, H))
    assert (out / "labels").is_dir() and (out / "overlay").is_dir()
    assert read_csv(out / "joints.csv") == [["frame", "joint", "part_a", "part_b", "x", "y"]]
    assert read_csv(out / "parts.csv")[0][:2] == ["frame", "part"]
    rng = np.random.default_rng(0)
    labels, overlays = [], []
    for f in range(3):
        lab = rng.integers(0, 4, (H, W), dtype=np.uint8)
        ov = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        w.write_frame(f, labels=lab, overlay=ov)
        w.add_part_rows([part_row(f, 2), part_row(f, 3)])
        if f == 2:
            w.add_joint_rows([{"frame": f, "joint": 1, "part_a": 2, "part_b": 3, "x": 12.25, "y": np.float64(7.5)}])
        labels.append(lab)
        overlays.append(ov)
        # after each frame the tables hold exactly the finished frames
        rows = read_csv(out / "parts.csv")
        assert len(rows) == 1 + 2 * (f + 1)
    w.write_summary(good_summary())

    top = sorted(os.listdir(out))
    assert top == ["joints.csv", "labels", "overlay", "parts.csv", "summary.json"]  # no temp files
    assert sorted(os.listdir(out / "labels")) == ["0000.png", "0001.png", "0002.png"]
    assert sorted(os.listdir(out / "overlay")) == ["0000.png", "0001.png", "0002.png"]
    for f in range(3):
        lab = cv2.imread(str(out / "labels" / f"{f:04d}.png"), cv2.IMREAD_UNCHANGED)
        assert lab.dtype == np.uint8 and lab.shape == (H, W)
        np.testing.assert_array_equal(lab, labels[f])
        ov = cv2.cvtColor(cv2.imread(str(out / "overlay" / f"{f:04d}.png")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(ov, overlays[f])  # stored as RGB
    parts = read_csv(out / "parts.csv")
    assert parts[0] == ["frame", "part", "cx", "cy", "angle", "rms"]
    assert parts[1] == ["0", "2", "12.5", "4.25", "0.1", "0.3"]
    joints = read_csv(out / "joints.csv")
    assert joints == [["frame", "joint", "part_a", "part_b", "x", "y"], ["2", "1", "2", "3", "12.25", "7.5"]]
    assert json.loads((out / "summary.json").read_text()) == good_summary()


def test_part_columns_order_and_mismatch(tmp_path):
    w = ResultsWriter(tmp_path, image_size=(W, H))
    w.add_part_rows([{"rms": 1.0, "part": 1, "a0": 2.0, "frame": 0}])
    assert read_csv(tmp_path / "parts.csv")[0] == ["frame", "part", "rms", "a0"]
    with pytest.raises(ValueError, match="missing"):
        w.add_part_rows([{"frame": 1, "part": 1, "rms": 1.0}])
    with pytest.raises(ValueError, match="unexpected"):
        w.add_part_rows([{"frame": 1, "part": 1, "rms": 1.0, "a0": 1.0, "b0": 0.0}])
    assert len(read_csv(tmp_path / "parts.csv")) == 2  # failed calls wrote nothing
    with pytest.raises(ValueError, match="frame"):
        ResultsWriter(tmp_path / "x", image_size=(W, H)).add_part_rows([{"part": 1, "rms": 0.0}])
    with pytest.raises(ValueError, match="missing"):
        w.add_joint_rows([{"frame": 0, "joint": 1, "part_a": 1, "part_b": 2, "x": 0.0}])


def test_joints_3d_column(tmp_path):
    w = ResultsWriter(tmp_path, image_size=(W, H), joint_dim=3)
    w.add_joint_rows([{"frame": 0, "joint": 1, "part_a": 1, "part_b": 2, "x": 1.0, "y": 2.0, "z": 3.5}])
    assert read_csv(tmp_path / "joints.csv") == [
        ["frame", "joint", "part_a", "part_b", "x", "y", "z"],
        ["0", "1", "1", "2", "1", "2", "3.5"],
    ]


def test_write_frame_checks(tmp_path):
    w = ResultsWriter(tmp_path, image_size=(W, H))
    ok_lab, ok_ov = np.zeros((H, W), np.uint8), np.zeros((H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="labels"):
        w.write_frame(0, labels=np.zeros((W, H), np.uint8), overlay=ok_ov)
    with pytest.raises(TypeError, match="labels"):
        w.write_frame(0, labels=ok_lab.astype(np.int32), overlay=ok_ov)
    with pytest.raises(ValueError, match="overlay"):
        w.write_frame(0, labels=ok_lab, overlay=np.zeros((H, W), np.uint8))
    with pytest.raises(ValueError, match="index"):
        w.write_frame(-1, labels=ok_lab, overlay=ok_ov)
    assert os.listdir(tmp_path / "labels") == []
    w.write_frame(12345, labels=ok_lab, overlay=ok_ov)
    assert os.listdir(tmp_path / "labels") == ["12345.png"]


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda s: s.pop("joints"), "joints"),
        (lambda s: s.update(version=2), "version"),
        (lambda s: s.update(frames=True), "frames"),
        (lambda s: s.update(frames=-1), "frames"),
        (lambda s: s.update(image_size=[W]), "image_size"),
        (lambda s: s.update(image_size=[W + 1, H]), "image_size"),
        (lambda s: s["parts"][0].update(id=0), r"parts\[0\]\.id"),
        (lambda s: s["parts"][1].update(id=2), "twice"),
        (lambda s: s["parts"][0].pop("created_frame"), "created_frame"),
        (lambda s: s["parts"][0].update(parent=1.5), "parent"),
        (lambda s: s["splits"][0].update(into=[2]), r"splits\[0\]\.into"),
        (lambda s: s["joints"][0].update(parts=[2, "3"]), r"joints\[0\]\.parts"),
        (lambda s: s["joints"][0].pop("established_frame"), "established_frame"),
        (lambda s: s.update(timing={"seconds": 1.0}), "frames_per_second"),
        (lambda s: s["timing"].update(frames_per_second=float("inf")), "frames_per_second"),
        (lambda s: s.update(parts={"id": 1}), "parts"),
    ],
)
def test_summary_validation(tmp_path, mutate, match):
    validate_summary(good_summary())  # the reference is valid
    s = good_summary()
    mutate(s)
    w = ResultsWriter(tmp_path, image_size=(W, H))
    with pytest.raises(ValueError, match=match):
        w.write_summary(s)
    assert not (tmp_path / "summary.json").exists()


def test_summary_numpy_values_and_root_part(tmp_path):
    s = good_summary()
    s["frames"] = np.int64(3)
    s["parts"] = [{"id": np.int32(1), "parent": None, "created_frame": 0}]
    s["splits"], s["joints"] = [], []
    s["timing"] = {"seconds": np.float32(2.0), "frames_per_second": 1.5}
    ResultsWriter(tmp_path, image_size=(W, H)).write_summary(s)
    got = json.loads((tmp_path / "summary.json").read_text())
    assert got["frames"] == 3 and got["parts"] == [{"id": 1, "parent": None, "created_frame": 0}]
    assert got["timing"]["seconds"] == 2.0


def test_atomic_write_keeps_old_content_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "a.txt"
    atomic_write_text(target, "old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(target, "new")
    monkeypatch.undo()
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["a.txt"]  # the temporary file was removed


def test_write_png_and_csv_helpers(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200  # red
    write_png(tmp_path / "x.png", rgb)
    bgr = cv2.imread(str(tmp_path / "x.png"))
    assert bgr[0, 0].tolist() == [0, 0, 200]
    with pytest.raises(TypeError):
        write_png(tmp_path / "y.png", rgb.astype(np.float32))
    assert sorted(os.listdir(tmp_path)) == ["x.png"]
    rows = [{"it": i, "loss": np.float64(1.0 / (i + 1)), "note": "a,b" if i else None} for i in range(3)]
    write_csv(tmp_path / "log.csv", rows)
    with open(tmp_path / "log.csv", newline="") as f:
        got = list(csv.DictReader(f))
    assert [r["it"] for r in got] == ["0", "1", "2"]
    assert float(got[2]["loss"]) == pytest.approx(1 / 3, rel=1e-9)
    assert got[0]["note"] == "" and got[1]["note"] == "a,b"
    write_csv(tmp_path / "empty.csv", [], columns=["a", "b"])
    assert (tmp_path / "empty.csv").read_text() == "a,b\n"


def test_clean_removes_only_stale_outputs(tmp_path):
    w = ResultsWriter(tmp_path, image_size=(W, H))
    z2, z3 = np.zeros((H, W), np.uint8), np.zeros((H, W, 3), np.uint8)
    for f in range(3):
        w.write_frame(f, labels=z2, overlay=z3)
    (tmp_path / "notes.txt").write_text("keep me")
    (tmp_path / "labels" / "README").write_text("keep me too")
    ResultsWriter(tmp_path, image_size=(W, H))
    assert sorted(os.listdir(tmp_path / "labels")) == ["README"]
    assert os.listdir(tmp_path / "overlay") == []
    assert (tmp_path / "notes.txt").read_text() == "keep me"
    ResultsWriter(tmp_path / "a" / "b", image_size=(W, H))  # nested folders are created
    assert (tmp_path / "a" / "b" / "labels").is_dir()
