"""The pipeline on frames drawn in a painter's order (the later link over the earlier):
the overlap at the joint is learnt from the shading and labelled the front link's."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from torch_artseg.data import robot_arm_2link
from torch_artseg.pipeline import run_sequence
from torch_artseg.segmentation.overlap import OverlapOrder


def _painter_frames(seq, seed=0):
    """``(frames (T, H, W, 3) uint8, labels (T, H, W))`` of ``seq``'s links as capsules of
    their base radii, each shaded by its own lateral coordinate, the later drawn over the
    earlier, on a grey gradient with noise of 4 grey levels."""
    rng = np.random.default_rng(seed)
    T, H, W = seq.frames.shape[:3]
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    bg = 0.75 + 0.1 * (xx - W / 2) / W
    frames, labels = [], []
    for t in range(T):
        v = seq.link_axes[t]
        lab = np.zeros((H, W), np.uint8)
        shade = np.zeros((H, W))
        for k in range(v.shape[0] - 1):
            a, b, r = v[k], v[k + 1], float(seq.radii[k, 0])
            ab = b - a
            u = np.clip(((xx - a[0]) * ab[0] + (yy - a[1]) * ab[1]) / (ab @ ab), 0, 1)
            inside = np.hypot(xx - a[0] - u * ab[0], yy - a[1] - u * ab[1]) < r
            s = np.clip(((yy - a[1]) * ab[0] - (xx - a[0]) * ab[1]) / np.linalg.norm(ab) / r, -1, 1)
            lab[inside] = k + 1
            shade[inside] = (0.1 + 0.35 * (s[inside] + 1) / 2)
        img = np.where(lab[..., None] > 0, shade[..., None] * np.array([1.0, 0.9, 0.8]), bg[..., None])
        img = img + rng.normal(0, 4 / 255, img.shape)
        frames.append(np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8))
        labels.append(lab)
    return np.stack(frames), np.stack(labels)


def _accuracy(truth, found):
    """Over the true object pixels, after matching found ids to true ids by overlap."""
    obj = truth > 0
    ids = [i for i in np.unique(found[obj]) if i]
    mapped = np.zeros_like(found)
    for i in ids:
        mapped[found == i] = np.bincount(truth[found == i], minlength=3)[1:].argmax() + 1
    return float((mapped[obj] == truth[obj]).mean())


@pytest.fixture(scope="module")
def painter_runs(tmp_path_factory):
    seq = robot_arm_2link(frames=60, seed=1)
    frames, truth = _painter_frames(seq)
    root = tmp_path_factory.mktemp("overlap")
    out = {}
    for mode in ("order", "nearest"):
        order = OverlapOrder() if mode == "order" else False
        res = run_sequence(frames, root / mode, overlap=order)
        labs = np.stack([cv2.imread(str(root / mode / "labels" / f"{t:04d}.png"), cv2.IMREAD_UNCHANGED)
                         for t in range(len(frames))])
        out[mode] = (res, labs, order)
    return seq, truth, out


def test_painter_order_labels_the_front_links_round_end(painter_runs):
    seq, truth, out = painter_runs
    T = truth.shape[0]
    q = slice(T - T // 4, T)
    res, labs, order = out["order"]
    assert len(res.summary["parts"]) == 2 == len(out["nearest"][0].summary["parts"])
    acc_order = np.mean([_accuracy(truth[t], labs[t]) for t in range(q.start, T)])
    acc_near = np.mean([_accuracy(truth[t], out["nearest"][1][t]) for t in range(q.start, T)])
    assert acc_near < 0.975  # the nearest rule gives half of the forearm's round end to the upper arm
    assert acc_order > 0.985 and acc_order > acc_near + 0.015
    # the decision: the part over the forearm's pixels is in front
    (a, b), = [tuple(j["parts"]) for j in res.summary["joints"]]
    forearm = np.bincount(labs[-1][truth[-1] == 2], minlength=256).argmax()
    assert order.front(a, b) == forearm


def test_overlap_argument_is_checked(tmp_path):
    with pytest.raises(TypeError, match="overlap"):
        run_sequence(np.zeros((2, 32, 32, 3), np.uint8), tmp_path / "o", overlap="yes")
