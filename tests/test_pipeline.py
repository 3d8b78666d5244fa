"""Tests of torch_artseg.pipeline: the results contract of DESIGN.md section 6.

The tracker is still being tuned, so nothing here asserts how many parts or joints are
found; only the contract (names, headers, types, consistency between the files) and the
behaviour on bad frames. Fast tracker options keep the runs short.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys

import cv2
import numpy as np
import pytest

from torch_artseg.data import robot_arm_2link
from torch_artseg.io import InputError, ResultsWriter, open_frames, validate_summary
from torch_artseg.pipeline import (
    PART_COLUMNS,
    auto_spacing,
    compare_to_ground_truth,
    plot_run,
    process_reader_available,
    run_sequence,
    write_synthetic_frames,
)
from torch_artseg.segmentation.tracker import TrackerOptions

FAST = TrackerOptions(iterations=4, n_samples=48, rounds=1)
T = 8
PART_HEADER = ["frame", "part", "x", "y", "angle", "a0", "a1", "a2", "eps", "taper",
               "b0", "b1", "b2", "bend_angle", "rms"]
JOINT_HEADER = ["frame", "joint", "part_a", "part_b", "x", "y"]


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def read_label(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


@pytest.fixture(scope="module")
def seq():
    # the first T frames of a 60-frame sequence: the motion per frame is that of a real
    # sequence (an 8-frame sequence would bend its joint by ~25 degrees a frame)
    full = robot_arm_2link(frames=60, seed=1)
    cut = {f.name: getattr(full, f.name)[:T] for f in dataclasses.fields(full)
           if isinstance(getattr(full, f.name), np.ndarray) and getattr(full, f.name).shape[:1] == (60,)}
    return dataclasses.replace(full, **cut)


@pytest.fixture(scope="module")
def run(seq, tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    folder = root / "frames"
    write_synthetic_frames(seq, folder)
    calls = []
    result = run_sequence(open_frames(folder), root / "out", options=FAST, spacing=5.0,
                          progress=lambda i, n: calls.append((i, n)))
    return result, calls, folder


def test_contract_files_and_headers(run):
    result, _, folder = run
    out = result.out_dir
    for name in ("summary.json", "parts.csv", "joints.csv", "labels", "overlay"):
        assert (out / name).exists(), name
    assert read_rows(out / "parts.csv")[0] == PART_HEADER == list(PART_COLUMNS)
    assert read_rows(out / "joints.csv")[0] == JOINT_HEADER
    assert sorted(p.name for p in (out / "labels").iterdir()) == [f"{i:04d}.png" for i in range(T)]
    assert sorted(p.name for p in (out / "overlay").iterdir()) == [f"{i:04d}.png" for i in range(T)]
    # no temporary files left behind
    assert not [p for p in out.rglob(".artseg-tmp-*")]


def test_summary_validates_and_matches_return(run, seq):
    result, _, folder = run
    s = json.loads((result.out_dir / "summary.json").read_text())
    validate_summary(s, image_size=(seq.frames.shape[2], seq.frames.shape[1]))
    assert s == result.summary
    assert s["version"] == 1 and s["frames"] == T and s["complete"] is True
    assert s["input_frames"] == T and s["input"] == str(folder)
    assert s["image_size"] == [320, 240]
    assert result.seconds == pytest.approx(s["timing"]["seconds"])
    assert result.frames_per_second == pytest.approx(T / result.seconds, rel=1e-9)
    # splits name parts that existed; joint parts are ids that appear in parts.csv
    rows = read_rows(result.out_dir / "parts.csv")[1:]
    seen_ids = {int(r[1]) for r in rows}
    for sp in s["splits"]:
        assert sp["part"] not in {p["id"] for p in s["parts"]}  # a split part is gone
        assert set(sp["into"]) <= seen_ids
    for j in s["joints"]:
        assert set(j["parts"]) <= {p["id"] for p in s["parts"]}
        assert 0 <= j["established_frame"] < T


def test_csv_rows_consistent_with_summary(run):
    result, _, _ = run
    s = result.summary
    rows = read_rows(result.out_dir / "parts.csv")[1:]
    frames = [int(r[0]) for r in rows]
    assert frames == sorted(frames) and set(frames) == set(range(T))
    for r in rows:
        assert len(r) == len(PART_HEADER)
        vals = [float(v) for v in r[2:]]
        assert np.all(np.isfinite(vals))
        a0, a1, a2 = vals[3], vals[4], vals[5]
        assert a0 > 0 and a1 > 0 and a2 > 0
        b0, b1, b2, bend = vals[8], vals[9], vals[10], vals[11]
        assert b1 <= b2 + 1e-9
        assert bend == pytest.approx(b0 * (b2 - b1), rel=1e-6, abs=1e-9)
        assert float(r[-1]) >= 0  # rms
    # parts alive at the end are those of the last frame's rows, once each
    last = [int(r[1]) for r in rows if int(r[0]) == T - 1]
    assert sorted(last) == sorted(p["id"] for p in s["parts"])
    assert len(set(last)) == len(last)
    jrows = read_rows(result.out_dir / "joints.csv")[1:]
    est = {j["id"]: j for j in s["joints"]}
    for r in jrows:
        f, jid = int(r[0]), int(r[1])
        assert jid in est and f >= est[jid]["established_frame"]
        assert np.isfinite([float(r[4]), float(r[5])]).all()
    for jid, j in est.items():
        at_last = [r for r in jrows if int(r[0]) == T - 1 and int(r[1]) == jid]
        assert len(at_last) == 1
        assert [int(at_last[0][2]), int(at_last[0][3])] == j["parts"]
        assert j["position"] == pytest.approx([float(at_last[0][4]), float(at_last[0][5])], rel=1e-8)


def test_labels_and_overlays(run, seq):
    result, _, _ = run
    out = result.out_dir
    rows = read_rows(out / "parts.csv")[1:]
    for f in range(T):
        lab = read_label(out / "labels" / f"{f:04d}.png")
        assert lab.dtype == np.uint8 and lab.shape == (240, 320)
        ids = {int(r[1]) for r in rows if int(r[0]) == f}
        assert set(np.unique(lab).tolist()) <= {0} | ids
        # every silhouette pixel is labelled: compare with the true object
        fg, truth = lab > 0, seq.labels[f] > 0
        iou = (fg & truth).sum() / (fg | truth).sum()
        assert iou > 0.9, (f, iou)
        ov = cv2.cvtColor(read_label(out / "overlay" / f"{f:04d}.png"), cv2.COLOR_BGR2RGB)
        assert ov.dtype == np.uint8 and ov.shape == (240, 320, 3)
        assert np.any(ov != seq.frames[f])  # the models were drawn


def test_progress_callback(run):
    _, calls, _ = run
    assert calls == [(i, T) for i in range(T)]


def test_write_synthetic_frames_roundtrip(seq, tmp_path):
    paths = write_synthetic_frames(seq, tmp_path / "f")
    assert [p.name for p in paths] == [f"{i:04d}.png" for i in range(T)]
    src = open_frames(tmp_path / "f")
    assert len(src) == T and src.image_size == (320, 240)
    for i, frame in src:
        np.testing.assert_array_equal(frame, seq.frames[i])
    with pytest.raises(ValueError, match="uint8"):
        write_synthetic_frames(np.zeros((2, 8, 8, 3), np.float32), tmp_path / "g")


def test_given_masks_label_exactly_the_mask(seq, tmp_path):
    masks = [seq.labels[i] > 0 for i in range(3)]
    result = run_sequence(seq.frames[:3], tmp_path / "out", masks=masks, options=FAST, spacing=5.0)
    assert result.summary["frames"] == 3 and "input" not in result.summary
    for i in range(3):
        lab = read_label(tmp_path / "out" / "labels" / f"{i:04d}.png")
        np.testing.assert_array_equal(lab > 0, masks[i])


def test_clear_frames_label_every_silhouette_pixel(seq, tmp_path):
    """A spur of the silhouette that no part's capsule reaches (a rough fit of a bend, a
    bump) still belongs to the object when no occluder is seen: it gets its nearest part."""
    masks = []
    for i in range(3):
        m = seq.labels[i] > 0
        ys, xs = np.nonzero(m)
        y0, x0 = int(ys.min()), int(xs[ys == ys.min()].mean())
        m = m.copy()
        m[max(y0 - 25, 0):y0 + 1, x0 - 1:x0 + 2] = True  # a thin spur, 25 px long
        masks.append(m)
    run_sequence(seq.frames[:3], tmp_path / "out", masks=masks, options=FAST, spacing=2.0)
    for i in range(3):
        lab = read_label(tmp_path / "out" / "labels" / f"{i:04d}.png")
        np.testing.assert_array_equal(lab > 0, masks[i])


def test_a_separate_patch_no_part_reaches_is_not_labelled(seq, tmp_path):
    """A patch of the silhouette apart from the object (a bright blotch of background taken
    for object) gets no part, however far the labels' nearest-part rule reaches."""
    masks = []
    for i in range(3):
        m = seq.labels[i] > 0
        ys, xs = np.nonzero(m)
        far = (slice(2, 14), slice(2, 14)) if ys.min() > 40 or xs.min() > 40 else (slice(-14, -2), slice(-14, -2))
        m = m.copy()
        m[far] = True
        masks.append((m, far))
    run_sequence(seq.frames[:3], tmp_path / "out", masks=[m for m, _ in masks], options=FAST, spacing=5.0)
    for i, (m, far) in enumerate(masks):
        lab = read_label(tmp_path / "out" / "labels" / f"{i:04d}.png")
        assert not lab[far].any()
        np.testing.assert_array_equal(lab > 0, (seq.labels[i] > 0))


def test_failing_frame_keeps_earlier_outputs(seq, tmp_path):
    frames = seq.frames[:5].copy()
    frames[3] = 90  # a blank frame: no object
    out = tmp_path / "out"
    with pytest.raises(InputError, match=r"frame 3\b"):
        run_sequence(frames, out, options=FAST, spacing=5.0)
    assert sorted(p.name for p in (out / "labels").iterdir()) == ["0000.png", "0001.png", "0002.png"]
    assert sorted(p.name for p in (out / "overlay").iterdir()) == ["0000.png", "0001.png", "0002.png"]
    s = json.loads((out / "summary.json").read_text())
    validate_summary(s, image_size=(320, 240))
    assert s["frames"] == 3 and s["complete"] is False and "frame 3" in s["error"]
    assert {int(r[0]) for r in read_rows(out / "parts.csv")[1:]} == {0, 1, 2}


def test_failing_first_frame_writes_empty_summary(tmp_path):
    frames = np.full((2, 40, 50, 3), 128, np.uint8)
    with pytest.raises(InputError, match="frame 0"):
        run_sequence(frames, tmp_path / "out", options=FAST)
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    validate_summary(s, image_size=(50, 40))
    assert s["frames"] == 0 and s["parts"] == [] and s["complete"] is False


def test_bad_arguments(seq, tmp_path):
    with pytest.raises(ValueError, match="spacing"):
        run_sequence(seq.frames[:2], tmp_path / "a", spacing=-1.0)
    with pytest.raises(ValueError, match="uint8"):
        run_sequence(seq.frames[:2].astype(np.float32), tmp_path / "b")
    with pytest.raises(TypeError, match="frames"):
        run_sequence(object(), tmp_path / "c")
    with pytest.raises(InputError, match="one mask per frame"):
        run_sequence(seq.frames[:2], tmp_path / "d", masks=[seq.labels[0] > 0])
    with pytest.raises(InputError, match="no frames"):
        run_sequence(seq.frames[:0], tmp_path / "e")
    with pytest.raises(ValueError, match="reader"):
        run_sequence(seq.frames[:2], tmp_path / "f", reader="pool")
    with pytest.raises(ValueError, match="image_border"):
        run_sequence(seq.frames[:2], tmp_path / "g", image_border="drop")
    with pytest.raises(TypeError, match="fill_labels"):
        run_sequence(seq.frames[:2], tmp_path / "h", fill_labels="yes")


def test_auto_spacing():
    assert auto_spacing(150.0) == 1.0
    assert auto_spacing(600.0) == pytest.approx(2.0)
    assert auto_spacing(5000.0) == 3.0
    with pytest.raises(ValueError):
        auto_spacing(0.0)


def test_plot_run(run, tmp_path):
    pytest.importorskip("matplotlib")
    result, _, _ = run
    path = plot_run(result.out_dir)
    assert path == result.out_dir / "parameters.png"
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
    assert img.std() > 5  # not a blank image
    with pytest.raises(FileNotFoundError, match="parts.csv"):
        plot_run(tmp_path)


def test_plot_run_without_matplotlib(run, monkeypatch):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes "import matplotlib" fail
    with pytest.raises(ImportError, match="'plot' extra"):
        plot_run(run[0].out_dir)


def test_compare_to_ground_truth(seq, tmp_path):
    """A hand-written results folder with one joint 5 px off the truth and one spurious."""
    w = ResultsWriter(tmp_path, image_size=(320, 240))
    true = seq.joints[:, 0]  # (T, 2): the elbow
    rows = []
    for f in range(2, T):
        rows.append({"frame": f, "joint": 1, "part_a": 2, "part_b": 3, "x": true[f, 0] + 3.0, "y": true[f, 1] - 4.0})
        rows.append({"frame": f, "joint": 4, "part_a": 3, "part_b": 5, "x": 0.0, "y": 0.0})
    w.add_joint_rows(rows)
    w.write_summary({
        "version": 1, "frames": T, "image_size": [320, 240],
        "parts": [{"id": i, "parent": 1, "created_frame": 1} for i in (2, 3, 5)],
        "splits": [], "joints": [{"id": 1, "parts": [2, 3], "established_frame": 2},
                                 {"id": 4, "parts": [3, 5], "established_frame": 2}],
        "timing": {"seconds": 1.0, "frames_per_second": 8.0},
    })
    cmp = compare_to_ground_truth(seq, tmp_path)
    assert (cmp.true_parts, cmp.found_parts, cmp.true_joints) == (2, 3, 1)
    by_id = {m.joint: m for m in cmp.joints}
    assert by_id[1].true_joint == 0 and by_id[1].frames == T - 2
    assert by_id[1].mean_error == pytest.approx(5.0) and by_id[1].last_error == pytest.approx(5.0)
    assert by_id[4].true_joint is None and np.isnan(by_id[4].mean_error)


class _ScriptedTracker:
    """Stands in for ArticulatedTracker with a known story, independent of its tuning:
    one part, split at frame 2 into parts 2 and 3 placed on the true links, joint 1
    established at frame 3 at the true elbow."""

    seq = None

    def __init__(self, *, options, dtype, device):
        import torch

        from torch_artseg.segmentation.tracker import Joint, Part, SplitEvent

        self.torch, self.Part, self.Joint, self.SplitEvent = torch, Part, Joint, SplitEvent
        self.parts, self.joints, self.splits, self.frame = [], [], [], -1

    def _params(self, segments):
        from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape

        torch = self.torch
        c, ang, half, rad = [], [], [], []
        for a, b, r in segments:
            d = b - a
            c.append((a + b) / 2)
            ang.append(np.arctan2(-d[0], d[1]))  # the model's major axis y along the link
            half.append(np.linalg.norm(d) / 2 + r)
            rad.append(r)
        t = lambda v: torch.tensor(np.asarray(v, np.float64))  # noqa: E731
        half = t(half)
        return PartParams(Pose(t(c), t(ang)), Shape(torch.ones_like(half), t(rad), half, None, torch.full_like(half, 0.3)),
                          GlobalDeformation(torch.zeros_like(half), torch.zeros_like(half), -half / 3, half / 3), None)

    def step(self, points, *, allow_split=True, occluded=None, border=None):
        from torch_artseg.segmentation.tracker import FrameState

        torch = self.torch
        self.frame += 1
        t = self.frame
        ax, r = self.seq.link_axes[t], self.seq.radii.mean(axis=1)
        split = None
        if t == 0:
            self.parts = [self.Part(1, None, 0, None)]
        if t == 2:
            self.parts = [self.Part(2, 1, 2, None), self.Part(3, 1, 2, None)]
            split = self.SplitEvent(2, 1, (2, 3))
            self.splits.append(split)
            self.joints.append(self.Joint(1, 2, 3, 2, torch.zeros(2), torch.zeros(2)))
        if t == 3:
            self.joints[0].established_frame = 3
        if len(self.parts) == 1:
            params = self._params([(ax[0], ax[-1], r.max())])
        else:
            params = self._params([(ax[0], ax[1], r[0]), (ax[1], ax[2], r[1])])
        for p in self.parts:
            p.rms_history.append(0.5)
        est = [(j, torch.tensor(self.seq.joints[t, 0])) for j in self.joints if j.established]
        B = len(self.parts)
        return FrameState(t, list(self.parts), params, est, torch.ones(B, len(points)) / B,
                          torch.full((B,), 0.5, dtype=torch.float64), split)


def test_splits_and_joints_reach_every_output(seq, tmp_path, monkeypatch):
    import torch_artseg.pipeline as pipeline

    monkeypatch.setattr(_ScriptedTracker, "seq", seq)
    monkeypatch.setattr(pipeline, "ArticulatedTracker", _ScriptedTracker)
    out = tmp_path / "out"
    result = run_sequence(seq.frames[:5], out, spacing=5.0)
    s = json.loads((out / "summary.json").read_text())
    validate_summary(s, image_size=(320, 240))
    assert s["splits"] == [{"frame": 2, "part": 1, "into": [2, 3]}]
    assert s["parts"] == [{"id": 2, "parent": 1, "created_frame": 2}, {"id": 3, "parent": 1, "created_frame": 2}]
    assert [(j["id"], j["parts"], j["established_frame"]) for j in s["joints"]] == [(1, [2, 3], 3)]
    assert s["joints"][0]["position"] == pytest.approx(seq.joints[4, 0].tolist())
    jrows = read_rows(out / "joints.csv")[1:]
    assert [(int(r[0]), int(r[1]), int(r[2]), int(r[3])) for r in jrows] == [(3, 1, 2, 3), (4, 1, 2, 3)]
    np.testing.assert_allclose([[float(r[4]), float(r[5])] for r in jrows], seq.joints[3:5, 0], atol=1e-6)
    prow = read_rows(out / "parts.csv")[1:]
    assert [(int(r[0]), int(r[1])) for r in prow] == [(0, 1), (1, 1), (2, 2), (2, 3), (3, 2), (3, 3), (4, 2), (4, 3)]
    # the labels follow the parts' outlines: part 2 on link 1, part 3 on link 2
    for f in range(2, 5):
        lab = read_label(out / "labels" / f"{f:04d}.png")
        truth = seq.labels[f]
        both = (lab > 0) & (truth > 0)
        assert set(np.unique(lab).tolist()) == {0, 2, 3}
        assert np.mean(lab[both] - 1 == truth[both]) > 0.9
    # the overlay marks the joint: a dark dot ringed in white at the elbow
    ov = cv2.cvtColor(read_label(out / "overlay" / "0004.png"), cv2.COLOR_BGR2RGB)
    x, y = np.rint(seq.joints[4, 0]).astype(int)
    assert ov[y, x].max() < 40
    cmp = compare_to_ground_truth(seq, out)
    assert cmp.joints[0].true_joint == 0 and cmp.joints[0].mean_error < 1e-6
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        pass
    else:
        assert plot_run(out).is_file()
    assert result.summary == s


def test_tracker_failure_is_an_internal_error(seq, tmp_path, monkeypatch):
    """A ValueError inside the tracker is not the user's fault: RuntimeError, outputs kept."""
    import torch_artseg.pipeline as pipeline

    class Failing(_ScriptedTracker):
        def step(self, points, *, allow_split=True, occluded=None, border=None):
            if self.frame == 0:
                raise ValueError("diverged")
            return super().step(points)

    monkeypatch.setattr(_ScriptedTracker, "seq", seq)
    monkeypatch.setattr(pipeline, "ArticulatedTracker", Failing)
    with pytest.raises(RuntimeError, match="frame 1.*diverged"):
        run_sequence(seq.frames[:3], tmp_path / "out", spacing=5.0)
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    validate_summary(s)
    assert s["frames"] == 1 and "diverged" in s["error"]
    assert (tmp_path / "out" / "labels" / "0000.png").is_file()
    assert not (tmp_path / "out" / "labels" / "0001.png").exists()


def test_background_writer_keeps_order_and_reports_errors():
    from torch_artseg.pipeline import _BackgroundWriter
    out = []
    bw = _BackgroundWriter(depth=2)
    for i in range(6):
        bw.submit(out.append, i)
    bw.drain()
    assert out == list(range(6))

    def boom(_):
        raise OSError("disk full")

    bw.submit(boom, 0)
    bw.submit(out.append, 99)  # later writes still run
    with pytest.raises(OSError, match="disk full"):
        bw.drain()
    assert out[-1] == 99
    bw.submit(boom, 0)
    bw.drain(quiet=True)  # on an error path: logged, not raised
    bw.close()


def test_prefetch_loads_in_order_ahead_and_raises_at_its_frame():
    """The reader thread loads frame after frame, at most ``depth`` ahead of the consumer;
    an error of frame t is raised when frame t is asked for, after the earlier ones."""
    import threading

    from torch_artseg.io import InputError
    from torch_artseg.pipeline import _Prefetch

    calls, lock = [], threading.Lock()

    def load(t):
        with lock:
            calls.append(t)
        if t == 3:
            raise InputError("frame 3: unreadable")
        return t * 10

    pre = _Prefetch(load, 6, depth=2)
    try:
        assert [pre.get(t) for t in range(3)] == [0, 10, 20]
        with pytest.raises(InputError, match="frame 3"):
            pre.get(3)
        assert pre.get(4) == 40
    finally:
        pre.close()
    assert calls == sorted(calls) and calls[:5] == [0, 1, 2, 3, 4]
    assert len(calls) <= 6


needs_fork = pytest.mark.skipif(not process_reader_available(), reason="no 'fork' start method here")


@needs_fork
def test_process_and_thread_readers_give_the_same_results(seq, tmp_path):
    """Separating the frames in a reader process or a thread changes nothing in the outputs."""
    outs = {}
    for mode in ("process", "thread"):
        run_sequence(seq.frames, tmp_path / mode, options=FAST, spacing=5.0, reader=mode)
        outs[mode] = tmp_path / mode
    for name in ("parts.csv", "joints.csv"):
        assert (outs["process"] / name).read_bytes() == (outs["thread"] / name).read_bytes()
    for t in range(T):
        a = read_label(outs["process"] / "labels" / f"{t:04d}.png")
        assert np.array_equal(a, read_label(outs["thread"] / "labels" / f"{t:04d}.png"))


@needs_fork
def test_process_reader_keeps_earlier_outputs_when_a_frame_fails(seq, tmp_path):
    """An error in the reader process (a blank frame: no object) reaches the caller at its
    frame as the same InputError, after the earlier frames' outputs are written."""
    frames = seq.frames[:5].copy()
    frames[3] = 90
    with pytest.raises(InputError, match=r"no object found in frame 3\b"):
        run_sequence(frames, tmp_path / "out", options=FAST, spacing=5.0, reader="process")
    assert sorted(p.name for p in (tmp_path / "out" / "labels").iterdir()) == ["0000.png", "0001.png", "0002.png"]
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["frames"] == 3 and s["complete"] is False


def _twice(t):
    if t == 3:
        raise InputError("frame 3: unreadable")
    return 2 * t


@needs_fork
def test_process_prefetch_loads_in_order_and_raises_at_its_frame():
    """The reader process returns frame after frame, in order; the error of frame t is
    raised when frame t is asked for, after the earlier ones, and the next still come."""
    from torch_artseg.pipeline import _ProcessPrefetch

    state = []

    def load(t):  # runs in the child: it keeps its own state, frame after frame
        state.append(t)
        return _twice(t), list(state)

    pre = _ProcessPrefetch(load, 6, depth=2)
    try:
        got = [pre.get(t) for t in range(3)]
        assert [g[0] for g in got] == [0, 2, 4]
        assert got[2][1] == [0, 1, 2]  # one worker, in order
        with pytest.raises(InputError, match="frame 3"):
            pre.get(3)
        assert pre.get(4)[0] == 8
    finally:
        pre.close()
    assert state == []  # the parent's copy is untouched


@needs_fork
def test_no_reader_process_inside_a_daemonic_process(seq, tmp_path, monkeypatch):
    """A daemonic process (a multiprocessing.Pool worker) may not have children: there the
    automatic choice is the thread, and asking for a process is a clear error."""
    import multiprocessing

    monkeypatch.setitem(multiprocessing.current_process()._config, "daemon", True)
    assert not process_reader_available()
    with pytest.raises(ValueError, match="reader='process'"):
        run_sequence(seq.frames[:2], tmp_path / "a", reader="process")
    run_sequence(seq.frames[:2], tmp_path / "b", options=FAST, spacing=5.0)  # auto: the thread
    assert sorted(p.name for p in (tmp_path / "b" / "labels").iterdir()) == ["0000.png", "0001.png"]


def test_a_dark_rim_is_labelled_but_not_fitted(tmp_path):
    """A magenta arm on near-black lit from above: its lower rim sinks into the background.
    The segmenter finds it by its profile (``Segmentation.rim``) and the labels take it, while
    the outline the parts are fitted to is the silhouette's without it: the same parts and
    joints as with the test off, more of the object labelled, hardly any background."""
    from torch_artseg.data import Background, Lighting, render_chain
    from torch_artseg.io import Segmenter

    a = np.radians(np.minimum(4.0 * np.arange(6.0), 60.0))
    seq = render_chain(lengths=[70, 60], radii=[[7.0, 7.0], [7.0, 7.0]], joint_angles=a[:, None],
                       base_xy=(90.0, 140.0), base_angle=-0.2, object_rgb=(0.95, 0.55, 0.95),
                       background=Background(rgb=(0.055, 0.055, 0.055)),
                       lighting=Lighting(direction=(0.0, -0.8, 0.6), ambient=0.12), seed=5)
    outs = {}
    for name, seg in (("off", Segmenter(dark_rim=None)), ("on", Segmenter())):
        run_sequence(seq.frames, tmp_path / name, options=FAST, spacing=3.0, segmenter=seg)
        outs[name] = tmp_path / name
    for table in ("parts.csv", "joints.csv"):
        assert read_rows(outs["on"] / table) == read_rows(outs["off"] / table)
    for i in range(len(a)):
        on, off = (read_label(outs[k] / "labels" / f"{i:04d}.png") for k in ("on", "off"))
        obj = seq.labels[i] > 0
        assert ((on > 0) & obj).sum() >= ((off > 0) & obj).sum() + 0.03 * obj.sum()
        assert ((on > 0) & ~obj).sum() <= ((off > 0) & ~obj).sum() + 0.01 * obj.sum()


def test_labels_without_fill_are_the_silhouette_and_its_rim(seq, tmp_path):
    """With ``fill_labels=False`` a frame's labels are its silhouette's pixels and the dark
    rim the segmenter found, nothing else; by default the parts' capsules also fill what
    the silhouette misses where it surrounds it, a superset."""
    from torch_artseg.io import Segmenter

    frames = seq.frames[:4]
    run_sequence(frames, tmp_path / "sil", options=FAST, spacing=3.0, fill_labels=False)
    run_sequence(frames, tmp_path / "fill", options=FAST, spacing=3.0)
    seg = Segmenter()
    for i in range(len(frames)):
        s = seg.segment(frames[i])
        evidence = s.mask | s.rim
        sil = read_label(tmp_path / "sil" / "labels" / f"{i:04d}.png") > 0
        fill = read_label(tmp_path / "fill" / "labels" / f"{i:04d}.png") > 0
        assert not (sil & ~evidence).any()
        assert not (sil & ~fill).any()
        assert (fill & ~evidence).sum() <= 0.01 * evidence.sum()
