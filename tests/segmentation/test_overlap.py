import math

import numpy as np
import pytest

from torch_artseg.segmentation.labels import AxisSegment, label_pixels
from torch_artseg.segmentation.overlap import (
    OverlapEvidence,
    OverlapOrder,
    overlap_evidence,
    relabel_front,
)

H, W = 120, 160
JOINT = np.array([80.0, 60.0])


def _link_fields(a, b, r):
    """Signed distance to the capsule ``a b`` (radius ``r``), the lateral offset from
    its line over ``r`` and the unit surface normal (x, y, z) of the capsule seen from
    +z at every pixel centre (brute force, independent of the module)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    ab = b - a
    L2 = ab @ ab
    t = np.clip(((xx - a[0]) * ab[0] + (yy - a[1]) * ab[1]) / L2, 0, 1)
    ox, oy = xx - a[0] - t * ab[0], yy - a[1] - t * ab[1]
    d = np.hypot(ox, oy) - r
    lat = ((yy - a[1]) * ab[0] - (xx - a[0]) * ab[1]) / math.sqrt(L2) / r
    nz = np.sqrt(np.clip(1 - (ox * ox + oy * oy) / (r * r), 0, 1))
    return d, lat, np.stack([ox / r, oy / r, nz], -1)


def _scene(draw="b", angle=60.0, r=(10.0, 10.0), flat=False, seed=0, noise=0.01):
    """Two joined links, ``a`` coming from the left into JOINT, ``b`` leaving it bent by
    ``angle`` degrees. ``draw``: "b" (b painted over a), "a" (a over b), "nearest"
    (each pixel shaded and labelled by the link of nearest surface) or "sphere" (the
    same, Lambert-shaded by the capsule's 3D normal: round ends as spheres). Returns
    ``(image (H, W, 3) float, truth labels, segments)``."""
    rng = np.random.default_rng(seed)
    a0 = JOINT - np.array([55.0, 0.0])
    th = math.radians(angle)
    b1 = JOINT + 55.0 * np.array([math.cos(th), math.sin(th)])
    da, sa, na = _link_fields(a0, JOINT, r[0])
    db, sb, nb = _link_fields(JOINT, b1, r[1])
    if draw in ("nearest", "sphere"):
        lab = np.where((da < 0) | (db < 0), np.where(da <= db, 1, 2), 0)
    elif draw == "b":
        lab = np.where(db < 0, 2, np.where(da < 0, 1, 0))
    else:
        lab = np.where(da < 0, 1, np.where(db < 0, 2, 0))
    s = np.clip(np.where(lab == 1, sa, sb), -1, 1)
    shade = np.full((H, W), 0.45) if flat else 0.15 + 0.6 * (s + 1) / 2
    if draw == "sphere":
        light = np.array([0.6, -0.3, 0.74]) / np.linalg.norm([0.6, -0.3, 0.74])
        shade = 0.1 + 0.8 * np.clip(np.where((lab == 1)[..., None], na, nb) @ light, 0, 1)
    img = np.full((H, W, 3), 0.9)
    img[lab > 0] = shade[lab > 0, None] * np.array([1.0, 0.8, 0.6])
    img = img + rng.normal(0, noise, img.shape)
    segs = [AxisSegment(1, a0, JOINT.copy(), r[0]), AxisSegment(2, JOINT.copy(), b1, r[1])]
    return img, lab.astype(np.uint8), segs


def _learn(draw, **kw):
    order = OverlapOrder()
    for seed in range(10):
        img, truth, segs = _scene(draw, seed=seed, **kw)
        near = label_pixels(truth > 0, segs, margin=math.inf)
        order.update(img, near, segs, [(1, 2, JOINT)])
    return order, img, truth, near, segs


@pytest.mark.parametrize("draw,front", [("b", 2), ("a", 1)])
@pytest.mark.parametrize("r", [(10.0, 10.0), (12.0, 8.0)])
def test_painter_order_is_found_and_labels_follow_it(draw, front, r):
    order, img, truth, near, segs = _learn(draw, r=r)
    assert order.front(1, 2) == front
    assert order.front(2, 1) == front
    fixed = order.apply(near, truth > 0, segs, [(1, 2, JOINT)])
    obj = truth > 0
    acc_near = (near[obj] == truth[obj]).mean()
    acc_fixed = (fixed[obj] == truth[obj]).mean()
    assert acc_near < 0.98  # the nearest rule gives about half the front link's round end away
    assert acc_fixed > 0.995
    assert (fixed[~obj] == 0).all()


@pytest.mark.parametrize("draw,kw", [("nearest", dict()), ("nearest", dict(r=(12.0, 8.0))),
                                     ("nearest", dict(angle=30.0)), ("sphere", dict()),
                                     ("sphere", dict(r=(12.0, 8.0))), ("sphere", dict(angle=100.0))])
def test_nearest_shading_keeps_the_nearest_rule(draw, kw):
    order, img, truth, near, segs = _learn(draw, **kw)
    assert order.front(1, 2) is None
    ev = order.evidence(1, 2)
    assert ev.a_gain < 0 and ev.b_gain < 0  # each disputed pixel is its nearest part's shading
    assert order.apply(near, truth > 0, segs, [(1, 2, JOINT)]) is near


def test_flat_shading_decides_nothing():
    order, *_ = _learn("b", flat=True)
    assert order.front(1, 2) is None


def test_an_occasional_gain_decides_nothing():
    """A front is decided only when most frames agree: seven painter frames among three
    nearest-shaded ones give a clear summed gain but too few agreeing frames."""
    order = OverlapOrder()
    strict = OverlapOrder(min_agreement=0.0)
    for seed in range(10):
        img, truth, segs = _scene("b" if seed < 7 else "nearest", seed=seed)
        near = label_pixels(truth > 0, segs, margin=math.inf)
        order.update(img, near, segs, [(1, 2, JOINT)])
        strict.update(img, near, segs, [(1, 2, JOINT)])
    ev = order.evidence(1, 2)
    assert ev.b_gain / ev.b_total > 0.2 and ev.a_gain < 0
    assert strict.front(1, 2) == 2
    assert order.front(1, 2) is None


def test_too_few_pixels_decide_nothing():
    order = OverlapOrder(min_pixels=1000.0)
    img, truth, segs = _scene("b")
    order.update(img, label_pixels(truth > 0, segs, margin=math.inf), segs, [(1, 2, JOINT)])
    assert order.front(1, 2) is None
    assert order.evidence(1, 2).b_pixels > 0


def test_evidence_is_symmetric_in_the_parts_and_accepts_uint8():
    img, truth, segs = _scene("b")
    near = label_pixels(truth > 0, segs, margin=math.inf)
    ab = overlap_evidence(img, near, segs[0], segs[1], [JOINT])
    ba = overlap_evidence(img, near, segs[1], segs[0], [JOINT])
    np.testing.assert_allclose(ab[:3], ba[3:])
    np.testing.assert_allclose(ab[3:], ba[:3])
    u8 = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    e8 = overlap_evidence(u8, near, segs[0], segs[1], [JOINT])
    assert e8.b_gain / e8.b_total == pytest.approx(ab.b_gain / ab.b_total, abs=0.02)
    grey = overlap_evidence(img.mean(-1), near, segs[0], segs[1], [JOINT])
    assert grey.b_gain > 0 and grey.a_gain < 0


def test_evidence_is_empty_when_a_part_is_off_the_image_or_unlabelled():
    img, truth, segs = _scene("b")
    near = label_pixels(truth > 0, segs, margin=math.inf)
    assert overlap_evidence(img, np.zeros_like(near), segs[0], segs[1], [JOINT]) == OverlapEvidence(0, 0, 0, 0, 0, 0)
    far = [AxisSegment(1, np.array([-500.0, -500.0]), np.array([-400.0, -500.0]), 5.0),
           AxisSegment(2, np.array([-400.0, -500.0]), np.array([-300.0, -500.0]), 5.0)]
    assert overlap_evidence(img, near, far[0], far[1], [np.array([-400.0, -500.0])]).a_pixels == 0


def test_relabel_front_only_takes_the_back_parts_mask_pixels_near_the_joint():
    img, truth, segs = _scene("b")
    near = label_pixels(truth > 0, segs, margin=math.inf)
    mask = truth > 0
    mask[:, :70] = False  # pixels outside the mask are never labelled
    out = relabel_front(near, mask, segs[1], segs[0], JOINT)
    changed = out != near
    assert changed.any() and (near[changed] == 1).all() and (out[changed] == 2).all()
    assert not changed[:, :70].any()
    assert (np.hypot(*(np.argwhere(changed)[:, ::-1] - JOINT).T) <= 10.0 + 1.0).all()
    assert out is not near


def test_input_and_option_errors():
    img, truth, segs = _scene("b")
    with pytest.raises(ValueError, match="one size"):
        overlap_evidence(img[:10], truth, segs[0], segs[1], [JOINT])
    with pytest.raises(ValueError, match="joints"):
        overlap_evidence(img, truth, segs[0], segs[1], [])
    for bad in (dict(min_ratio=1.0), dict(min_ratio=float("nan")), dict(min_pixels=-1.0), dict(bins=1),
                dict(bins=2.5), dict(min_agreement=1.5), dict(min_agreement=float("inf"))):
        with pytest.raises(ValueError):
            OverlapOrder(**bad)


@pytest.mark.parametrize("off", [(2.0, 0.0), (0.0, 2.0), (-2.0, 0.0), (0.0, -2.0)])
@pytest.mark.parametrize("draw,front", [("b", 2), ("a", 1), ("nearest", None), ("sphere", None)])
def test_decisions_hold_with_capsules_fitted_2px_off(draw, front, off):
    """Fitted capsules: the joint 2 px off and both half-widths 1.5 px too wide."""
    order = OverlapOrder()
    j = JOINT + np.array(off)
    for seed in range(10):
        img, truth, segs = _scene(draw, seed=seed)
        fit = [AxisSegment(1, segs[0].start, j, segs[0].half_width + 1.5),
               AxisSegment(2, j, segs[1].end, segs[1].half_width + 1.5)]
        order.update(img, label_pixels(truth > 0, fit, margin=math.inf), fit, [(1, 2, j)])
    assert order.front(1, 2) == front


def test_excluded_pixels_enter_no_evidence():
    """``update(exclude=...)`` (an occluder's pixels): excluded pixels are no part's, a
    joint whose neighbourhood holds one learns nothing, and no exclusion is no mask."""
    img, truth, segs = _scene("b")
    near = label_pixels(truth > 0, segs, margin=math.inf)
    yy, xx = np.mgrid[0:H, 0:W]
    plain, none, empty, far, manual, at_joint = (OverlapOrder() for _ in range(6))
    plain.update(img, near, segs, [(1, 2, JOINT)])
    none.update(img, near, segs, [(1, 2, JOINT)], exclude=None)
    empty.update(img, near, segs, [(1, 2, JOINT)], exclude=np.zeros((H, W), bool))
    assert plain.evidence(1, 2) == none.evidence(1, 2) == empty.evidence(1, 2)
    # a patch over link a's far end: the same evidence as those pixels labelled 0
    patch = xx < 45
    far.update(img, near, segs, [(1, 2, JOINT)], exclude=patch)
    manual.update(img, np.where(patch, 0, near), segs, [(1, 2, JOINT)])
    assert far.evidence(1, 2) == manual.evidence(1, 2)
    assert far.evidence(1, 2) != plain.evidence(1, 2)
    assert far.evidence(1, 2).b_pixels == plain.evidence(1, 2).b_pixels > 0  # the joint's pixels are kept
    # a pixel within the joint's reach (twice the half-width and a pixel): nothing learnt
    spot = (xx == int(JOINT[0]) + 20) & (yy == int(JOINT[1]))
    at_joint.update(img, near, segs, [(1, 2, JOINT)], exclude=spot)
    assert at_joint.evidence(1, 2) == OverlapEvidence(0.0, 0.0, 0, 0.0, 0.0, 0)
    with pytest.raises(ValueError, match="exclude"):
        plain.update(img, near, segs, [(1, 2, JOINT)], exclude=patch[:10])
