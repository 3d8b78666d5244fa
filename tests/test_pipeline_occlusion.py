"""End to end: an occluder of another colour crosses a 3-link chain after its parts have
split; its pixels must not be labelled as a part and the parts must hold."""

import cv2
import numpy as np
import pytest
import torch

from torch_artseg.data import chain_vertices, render_chain
from torch_artseg.data.synthetic import Background, Lighting, Occluder
from torch_artseg.pipeline import run_sequence

T = 36


def _ramp(t0, t1):
    u = np.clip((np.arange(T) - t0) / (t1 - t0), 0, 1)
    return u * u * (3 - 2 * u)


@pytest.fixture(scope="module")
def occluded(tmp_path_factory):
    torch.set_num_threads(1)
    q = np.stack([np.radians(60) * _ramp(3, 12), np.radians(-55) * _ramp(5, 14)], 1)
    lengths, radii = np.array([70.0, 60.0, 55.0]), np.array([12.0, 10.0, 9.0])
    base, angle = np.array([60.0, 150.0]), -0.3
    verts = chain_vertices(lengths, q, np.broadcast_to(base, (T, 2)), np.full(T, angle))
    a, b = verts[26, 1], verts[26, 2]  # the middle link, at the occluder's middle frame
    mid = a + 0.5 * (b - a)
    across = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    occ = Occluder(start_frame=19, end_frame=33, start_xy=tuple(mid - 45 * across),
                   end_xy=tuple(mid + 45 * across), size=(18.0, 12.0), rgb=(0.2, 0.7, 0.3))
    seq = render_chain(lengths=lengths, radii=radii, joint_angles=q, base_xy=base, base_angle=angle,
                       object_rgb=(0.85, 0.55, 0.3), background=Background(rgb=(0.15, 0.15, 0.2), gradient=0.1),
                       lighting=Lighting(specular=0.15), noise_sigma=4 / 255, blur_sigma=0.6,
                       occluder=occ, seed=0)
    out = tmp_path_factory.mktemp("occluded")
    res = run_sequence(seq.frames, out)
    labels = np.stack([cv2.imread(str(out / "labels" / f"{t:04d}.png"), cv2.IMREAD_UNCHANGED) for t in range(T)])
    return seq, res.summary, labels


def test_occluder_is_not_labelled(occluded):
    seq, _, labels = occluded
    hidden_frames = np.flatnonzero(seq.occluder.reshape(T, -1).any(-1))
    assert len(hidden_frames) >= 10
    assert (labels[seq.occluder] != 0).mean() < 0.01
    # the object's visible pixels keep their labels meanwhile
    vis = seq.labels[hidden_frames] > 0
    assert (labels[hidden_frames][vis] != 0).mean() > 0.9


def test_parts_hold_through_the_occlusion(occluded):
    seq, summary, _ = occluded
    assert len(summary["parts"]) == seq.n_links == 3
    assert len(summary["joints"]) == 2
    assert all(s["frame"] < 19 for s in summary["splits"])  # no split while it is in front


def test_frame_labels_fill_and_rest_only_away_from_an_occluders_cut():
    """Step 4's labels: a capsule's inside that the silhouette misses is labelled (away
    from an occluder's cut only), and a silhouette pixel that no capsule reaches goes to
    its nearest part, when an occluder is cut out only away from that cut (there its
    pixels could be the occluder's)."""
    from torch_artseg.pipeline import _frame_labels
    from torch_artseg.segmentation.labels import AxisSegment

    H, W = 80, 120
    caps = [AxisSegment(1, np.array([15.0, 40.0]), np.array([60.0, 40.0]), 8.0),
            AxisSegment(2, np.array([60.0, 40.0]), np.array([105.0, 40.0]), 8.0)]
    yy, xx = np.mgrid[0:H, 0:W]
    inside = (np.abs(yy - 40) <= 7) & (xx >= 15) & (xx <= 105)
    visible = inside.copy()
    missed = (yy == 46) & (xx >= 25) & (xx <= 35)  # an edge row the silhouette lost, on part 1
    hidden = (xx >= 85) & (xx <= 95)  # behind an occluder, on part 2
    visible &= ~missed & ~hidden
    bump = (yy >= 48) & (yy <= 57) & (xx >= 70) & (xx <= 74)  # beyond a half-width outside part 2
    visible |= bump
    bump_cut = (yy >= 48) & (yy <= 57) & (xx >= 98) & (xx <= 102)  # the same, within the cut below
    visible |= bump_cut
    frame = np.zeros((H, W, 3), np.uint8)
    near, clear = _frame_labels(frame, visible, caps, [])
    assert (clear[missed] == 1).all() and (clear[bump] == 2).all() and (near[bump] == 0).any()
    assert (clear[bump_cut] == 2).all() and (near[bump_cut] == 0).any()
    cut = (xx >= 77) & (xx <= 103)  # the occluder grown by a half-width
    near_o, occ = _frame_labels(frame, visible, caps, [], cut=cut)
    assert (occ[missed] == 1).all()  # away from the cut: filled
    assert (occ[hidden] == 0).all()  # the occluder's pixels: no part's
    assert (occ[bump] == 2).all()  # away from the cut: its nearest part
    assert (occ[bump_cut] == near_o[bump_cut]).all() and (occ[bump_cut] == 0).any()  # in it: none
    np.testing.assert_array_equal(occ[~cut], clear[~cut])
    near_n, none = _frame_labels(frame, visible, caps, [], fill=False)
    assert (none[missed] == 0).all() and (near_n[missed] == 0).all()
    # the nearest-capsule labels may keep the capsules' inside while the labels do not
    near_f, none_f = _frame_labels(frame, visible, caps, [], fill=False, fill_near=True)
    np.testing.assert_array_equal(near_f, near)
    np.testing.assert_array_equal(none_f, none)
    # and the other way round: the labels filled, the nearest-capsule labels the silhouette's
    near_s, clear_s = _frame_labels(frame, visible, caps, [], fill=True, fill_near=False)
    np.testing.assert_array_equal(near_s, near_n)
    np.testing.assert_array_equal(clear_s, clear)


def test_frame_labels_give_a_dark_rim_to_its_nearest_part():
    """A dark rim the segmenter left out of the silhouette (``Segmentation.rim``) is labelled
    with its nearest part, away from an occluder's cut and within a part's reach; the
    nearest-capsule labels that the occluder test learns from are those of the silhouette
    alone."""
    from torch_artseg.pipeline import _frame_labels
    from torch_artseg.segmentation.labels import AxisSegment

    H, W = 80, 120
    caps = [AxisSegment(1, np.array([15.0, 40.0]), np.array([60.0, 40.0]), 7.0),
            AxisSegment(2, np.array([60.0, 40.0]), np.array([105.0, 40.0]), 7.0)]
    yy, xx = np.mgrid[0:H, 0:W]
    visible = (np.abs(yy - 40) <= 6) & (xx >= 15) & (xx <= 105)
    rim = (yy >= 47) & (yy <= 48) & (xx >= 20) & (xx <= 100)  # two rows beyond the lower edge
    far = (yy >= 60) & (yy <= 61) & (xx >= 30) & (xx <= 40)  # beyond a part's reach
    frame = np.zeros((H, W, 3), np.uint8)
    base_near, base = _frame_labels(frame, visible, caps, [])
    near, labels = _frame_labels(frame, visible, caps, [], rim=rim | far)
    np.testing.assert_array_equal(near, base_near)  # the silhouette's own labels
    np.testing.assert_array_equal(labels[~(rim | far)], base[~(rim | far)])
    assert (labels[rim & (xx <= 55)] == 1).all() and (labels[rim & (xx >= 65)] == 2).all()
    assert (labels[far] == 0).all()
    cut = (xx >= 80) & (xx <= 103)
    _, occ = _frame_labels(frame, visible, caps, [], cut=cut, rim=rim)
    assert (occ[rim & cut] == 0).all() and (occ[rim & ~cut & (xx <= 55)] == 1).all()


def test_frame_labels_fill_a_notch_but_not_beyond_the_outline():
    """With ``fill``, a capsule's inside that the silhouette misses is labelled where the
    silhouette surrounds it (a streak along the link that its shading cut out, open at one
    end) but not where the capsule reaches beyond the silhouette's outline (a fit wider
    than the object); ``fill_near`` keeps the whole inside in the nearest-capsule labels."""
    from torch_artseg.pipeline import _frame_labels
    from torch_artseg.segmentation.labels import AxisSegment

    H, W = 80, 120
    caps = [AxisSegment(1, np.array([15.0, 40.0]), np.array([105.0, 40.0]), 8.0)]
    yy, xx = np.mgrid[0:H, 0:W]
    visible = (np.abs(yy - 40) <= 5) & (xx >= 15) & (xx <= 105)  # 3 px narrower than the capsule
    notch = (yy >= 42) & (yy <= 43) & (xx >= 40) & (xx <= 60)
    visible &= ~notch
    visible &= ~((yy >= 42) & (yy <= 45) & (xx >= 58) & (xx <= 60))  # its open end
    beyond = (np.abs(yy - 40) >= 6) & (np.abs(yy - 40) <= 7) & (xx >= 25) & (xx <= 95)
    frame = np.zeros((H, W, 3), np.uint8)
    near, labels = _frame_labels(frame, visible, caps, [])
    assert (labels[notch & (xx <= 56)] == 1).all()
    assert (labels[beyond] == 0).all() and (near[beyond] == 1).all()
    near_n, off = _frame_labels(frame, visible, caps, [], fill=False)
    assert (off[notch & ~visible] == 0).all() and (near_n[beyond] == 0).all()
