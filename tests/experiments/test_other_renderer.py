"""The second renderer of ``experiments/other_renderer.py`` draws its frames in the
project's pixel convention (pixel centres at integer coordinates): the joint errors and
labels measured on its frames rest on it (until session 36 its frames were 0.375 px off)."""

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments"))
other_renderer = pytest.importorskip("other_renderer")


def _flat_link(angle: float, centre=(80.3, 61.7), length=70.0, radius=9.0):
    """One link (2 frames, the same pose) at ``angle`` radians, as a sequence-like object."""
    d = np.array([math.cos(angle), math.sin(angle)])
    c = np.asarray(centre)
    axes = np.stack([c - 0.5 * length * d, c + 0.5 * length * d])
    return SimpleNamespace(frames=np.zeros((2, 120, 160, 3), np.uint8), link_axes=np.stack([axes, axes]),
                           radii=np.array([[radius, radius]])), axes, radius


@pytest.mark.parametrize("angle", [0.3, 1.1, 2.5])
def test_edges_lie_on_the_true_outline(angle):
    """Unshaded (ambient light only) and noiseless, a link's coverage across its two long
    edges crosses one half at its true radius on both sides, within 0.2 px; the labels'
    centroid is the link's within 0.2 px."""
    seq, axes, r = _flat_link(angle)
    style = dict(ambient=1.0, floor=1.0, noise=0)
    frames, labels, _ = other_renderer.render(seq, np.random.default_rng(0), style)
    img = frames[0].astype(np.float64).mean(-1)
    a, b = axes
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]])
    h, w = img.shape

    def sample(q):  # bilinear, q (M, 2)
        x0, y0 = np.floor(q[:, 0]).astype(int), np.floor(q[:, 1]).astype(int)
        fx, fy = q[:, 0] - x0, q[:, 1] - y0
        return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
                + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)

    for side in (1, -1):
        edges = []
        for f in np.linspace(0.3, 0.7, 9):
            p0 = a + f * (b - a)
            inside = sample(p0[None])[0]
            outside = sample((p0 + side * (r + 4) * n)[None])[0]  # the background just beyond
            s = np.arange(r - 3, r + 3, 0.02)
            cov = (sample(p0[None] + side * s[:, None] * n[None]) - outside) / (inside - outside)
            edges.append(s[np.argmax(cov < 0.5)])
        assert abs(np.mean(edges) - r) < 0.2, (side, np.mean(edges))
    yy, xx = np.nonzero(labels[0])
    np.testing.assert_allclose([xx.mean(), yy.mean()], (a + b) / 2, atol=0.2)


def test_a_highlight_turned_to_the_light_is_no_occluder(tmp_path, monkeypatch):
    """colour_specular_3_s46: the tip link turns its side to the light after the second
    split, and a clipped highlight runs along it that the colour model never learnt. It
    lies inside the parts' outlines and has the object's highlight colours: no frame is
    taken for occluded, and both joints are established where they are (until session 38
    every frame from 34 on was occluded and no joint was ever established)."""
    import torch_artseg.segmentation.tracker as tracker_mod

    told = []
    step = tracker_mod.ArticulatedTracker.step

    def spy(self, points, **kw):
        told.append(bool(kw.get("occluded")))
        return step(self, points, **kw)

    monkeypatch.setattr(tracker_mod.ArticulatedTracker, "step", spy)
    si, s, n_links = list(other_renderer.STYLES).index("colour_specular"), 46, 3
    seq = other_renderer.random_chain(n_links, seed=s + 10 * n_links)
    frames, labels, _ = other_renderer.render(seq, np.random.default_rng(1000 * si + s),
                                              other_renderer.STYLES["colour_specular"])
    row, _ = other_renderer.run_frames("cs", seq, frames, tmp_path, labels)
    assert not any(told), [t for t, o in enumerate(told) if o]
    assert row["parts"] == 3 and row["joints_found"] == 2, row
    errs = [float(e) for e in str(row["joint_err_median_px"]).split(";")]
    assert max(errs) < 2.5, errs
    assert row["label_acc_last_quarter"] > 0.95, row
