import numpy as np
import pytest

from torch_artseg.io.appearance import ColourModel
from torch_artseg.io.silhouette import largest_component


def test_colour_model_removes_an_occluder_of_another_colour():
    rng = np.random.default_rng(0)
    frame = np.zeros((50, 80, 3), np.uint8)
    obj = np.zeros((50, 80), bool)
    obj[10:40, 5:60] = True
    occ = np.zeros((50, 80), bool)
    occ[5:45, 50:75] = True
    shade = np.linspace(60, 120, 55)[None, :, None]  # shading along the object
    frame[10:40, 5:60] = np.clip(shade + rng.normal(0, 4, (30, 55, 3)), 0, 255).astype(np.uint8)
    cm = ColourModel()
    assert not cm.ready
    assert (cm.object_mask(frame, obj) == obj).all()  # unchanged until learnt
    cm.update(frame, obj)
    frame[occ] = (40, 200, 60)
    kept = cm.object_mask(frame, obj | occ)
    assert kept[occ].mean() < 0.01
    assert kept[obj & ~occ].mean() > 0.99


def test_colour_model_rejects_bad_rate():
    with pytest.raises(ValueError):
        ColourModel(rate=0.0)


def test_largest_component_opens_thin_rims():
    m = np.zeros((40, 40), bool)
    m[5:30, 5:30] = True
    m[35, 0:40] = True  # a 1-pixel rim, removed by the opening
    m[0:3, 35:38] = True  # a small separate blob
    out = largest_component(m)
    assert out.dtype == bool
    assert out[10, 10] and not out[35, 20] and not out[1, 36]
    assert not largest_component(np.zeros((5, 5), bool)).any()


# ----------------------------------------------------------------------------- foreign colour
# Synthetic frames made here (independent of the library's renderer): a horizontal
# cylinder-shaded capsule on a smooth background, optical blur, sensor noise.

import cv2  # noqa: E402

from torch_artseg.io.appearance import ForeignPixels, OcclusionDetector  # noqa: E402

H, W = 120, 200


def _scene(rng, *, albedo=(0.85, 0.55, 0.3), bg=(0.15, 0.15, 0.2), light=(-0.4, -0.5), gain=1.0,
           specular=0.0, occluder=None, occ_rgb=(0.2, 0.7, 0.3), blur=0.8, noise=4 / 255):
    """``frame uint8 (H, W, 3)``, object mask (pixel centres inside), occluder mask, background."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    cx0, cx1, cy, r = 40.0, 160.0, 60.0, 14.0
    px = np.clip(xx, cx0, cx1)
    dy, dx = yy - cy, xx - px
    d = np.hypot(dx, dy)
    obj = d < r
    rho = np.clip(d / r, 0, 1)
    nz = np.sqrt(1 - rho ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        nx, ny = np.where(d > 0, dx / d, 0) * rho, np.where(d > 0, dy / d, 0) * rho
    lx, ly = light
    lz = np.sqrt(max(1 - lx * lx - ly * ly, 0.05))
    ndl = np.maximum(nx * lx + ny * ly + nz * lz, 0)
    col = np.asarray(albedo)[None, None] * (0.3 + 0.7 * ndl)[..., None]
    if specular:
        hv = np.array([lx, ly, lz + 1.0]) / np.linalg.norm([lx, ly, lz + 1.0])
        col = col + specular * np.maximum(nx * hv[0] + ny * hv[1] + nz * hv[2], 0)[..., None] ** 20
    back = np.asarray(bg)[None, None] * (0.9 + 0.2 * xx / W)[..., None] * np.ones((H, W, 1))
    img = np.where(obj[..., None], col, back)
    occ = np.zeros((H, W), bool)
    if occluder is not None:
        ox, oy, a, b = occluder
        occ = ((xx - ox) / a) ** 2 + ((yy - oy) / b) ** 2 < 1
        img[occ] = np.asarray(occ_rgb)
    img = cv2.GaussianBlur(img, (0, 0), blur) * gain + rng.normal(0, noise, img.shape)
    frame = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
    return frame, obj, occ, back


def _silhouette(obj, occ):
    return obj | occ


def _learnt(rng, **kw):
    det = OcclusionDetector()
    for g in (0.99, 1.0, 1.01):
        frame, obj, _, _ = _scene(rng, gain=g, **kw)
        assert det.learn(frame, obj)
    return det


def test_foreign_blob_switches_on_and_off_again():
    rng = np.random.default_rng(1)
    det = _learnt(rng)
    flags, fractions, leaks, front = [], [], [], []
    # an occluder (another colour) crosses the object from below and leaves
    path = [None, None, (100, 130), (100, 105), (100, 80), (100, 70), (100, 60), (100, 50), (100, 40),
            (100, 15), (100, -15), None, None, None]
    for pos in path:
        frame, obj, occ, back = _scene(rng, occluder=None if pos is None else (pos[0], pos[1], 18, 12))
        sil = _silhouette(obj, occ)
        st = det.step(frame, sil, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8))
        flags.append(st.occluded)
        fractions.append(st.fraction)
        front.append(bool((occ & obj).sum() > 20))
        if occ.any() and (occ & obj).any():
            leaks.append(float((st.visible & occ).sum()) / occ.sum())
            assert (st.visible & obj & ~occ).sum() > 0.9 * (obj & ~occ).sum()
        det.learn(frame, st.visible)  # does nothing while the flag is on
    assert sum(front) >= 3
    assert not any(flags[:4]), (flags, fractions)  # off before it touches the object
    assert all(f for f, o in zip(flags, front) if o), (flags, fractions)  # on while in front of it
    assert flags[-1] is False and flags[-2] is False, (flags, fractions)  # off once it has gone
    assert max(leaks) < 0.02, leaks  # the occluder's pixels are cut out of the silhouette


def test_no_switch_on_for_shading_highlights_noise_and_rims():
    # the lighting direction (so the shading and the highlight move), brightness gain, noise
    # and blur vary from frame to frame, on dark and bright backgrounds (rims of mixed
    # colours): never foreign
    for albedo, bg, spec in (((0.85, 0.55, 0.3), (0.15, 0.15, 0.2), 0.3), ((0.1, 0.09, 0.06), (0.84, 0.83, 0.89), 0.06),
                             ((0.5, 0.5, 0.5), (0.3, 0.3, 0.3), 0.0)):
        rng = np.random.default_rng(2)
        det = _learnt(rng, albedo=albedo, bg=bg, specular=spec)
        for k in range(12):
            light = (0.5 * np.cos(0.5 * k), 0.5 * np.sin(0.5 * k))
            frame, obj, _, back = _scene(rng, albedo=albedo, bg=bg, light=light, gain=rng.uniform(0.97, 1.03),
                                         specular=spec, blur=rng.uniform(0.4, 1.0),
                                         noise=rng.uniform(2, 6) / 255)
            # the silhouette a segmenter gives is a little wider than the object (blurred rim)
            sil = cv2.dilate(obj.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            st = det.step(frame, sil, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8))
            assert not st.occluded and st.fraction < det.on_fraction, (albedo, k, st.fraction)
            assert (st.mask == sil).all() and (st.visible == sil).all()
            det.learn(frame, sil)


def test_close_colour_occluder_is_found_and_cut_out():
    rng = np.random.default_rng(3)
    det = _learnt(rng)
    # an orange object, a red-brown occluder (0.3 from it in RGB)
    frame, obj, occ, back = _scene(rng, occluder=(100, 70, 20, 13), occ_rgb=(0.75, 0.3, 0.2))
    st = det.step(frame, obj | occ, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8))
    assert st.occluded
    assert (st.mask & occ).sum() < 0.02 * occ.sum()


@pytest.mark.parametrize("cone", [4.0, None])
def test_an_occluder_inside_the_highlights_spread_is_off_the_objects_colour_cone(cone):
    """A blue object whose highlights clip to white: its RGB Gaussian stretches from dark
    blue to white, and a dark yellow occluder lies inside it. The yellow is off the
    object's dichromatic cone (body colour shaded plus white): found and cut out with the
    cone test, taken for the object without it."""
    rng = np.random.default_rng(5)
    det = OcclusionDetector(colours=ColourModel(cone=cone))
    for g in (0.99, 1.0, 1.01):
        frame, obj, _, _ = _scene(rng, gain=g, albedo=(0.2, 0.5, 0.8), specular=1.0)
        assert det.learn(frame, obj)
    frame, obj, occ, back = _scene(rng, albedo=(0.2, 0.5, 0.8), specular=1.0, occluder=(100, 70, 20, 13),
                                   occ_rgb=(0.4, 0.35, 0.05))
    assert np.median(det.colours.distance2(frame[occ])) < det.colours.threshold  # inside the Gaussian
    st = det.step(frame, obj | occ, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8))
    if cone is None:
        assert not st.occluded
    else:
        assert st.occluded and (st.mask & occ).sum() < 0.02 * occ.sum()
        assert (st.mask & obj & ~occ).sum() > 0.9 * (obj & ~occ).sum()


def test_the_colour_cone_holds_a_shaded_highlighted_object():
    """The object's own colours (shading, clipped highlights) lie on its cone: no pixel of
    it is foreign by the cone test; the distance is 0 on the cone's two edges."""
    rng = np.random.default_rng(6)
    cm = ColourModel()
    frame, obj, _, _ = _scene(rng, albedo=(0.2, 0.5, 0.8), specular=1.0)
    assert cm.update(frame, obj)
    on = np.stack([0.5 * cm.body, np.full(3, 0.4), 0.3 * cm.body + 0.2], 0)
    assert np.allclose(cm.cone_distance(on), 0.0, atol=1e-12)
    assert cm.cone_distance(np.array([[1.0, 0.0, 0.0]]))[0] > 0.3
    fp = cm.foreign(frame, obj)
    assert fp.fraction == 0.0


def test_occluder_beside_the_object_is_dropped_without_flag():
    rng = np.random.default_rng(4)
    det = _learnt(rng)
    frame, obj, occ, back = _scene(rng, occluder=(100, 105, 20, 10))  # below it, not touching
    assert not (cv2.dilate(occ.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & obj).any()
    st = det.step(frame, obj | occ, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8))
    assert not st.occluded
    assert not (st.mask & occ).any() and (st.mask & obj).sum() == obj.sum()


def test_occluder_cutting_the_object_in_two_keeps_both_pieces_visible():
    rng = np.random.default_rng(5)
    det = _learnt(rng)
    frame, obj, occ, back = _scene(rng, occluder=(90, 60, 10, 30))  # a band across the object
    st = det.step(frame, obj | occ, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8))
    assert st.occluded
    left, right = obj & ~occ & (np.arange(W) < 80)[None], obj & ~occ & (np.arange(W) > 100)[None]
    assert (st.mask & right).sum() > 0.9 * right.sum()  # the larger piece is the contour's
    assert (st.mask & left).sum() == 0
    assert (st.visible & left).sum() > 0.9 * left.sum()  # the other one is still labelled
    assert not (st.visible & occ).any()


def test_a_dark_object_keeps_its_pixels_next_to_the_occluder():
    # a dark object: the shade line of the occluder's colour, run down to black, passes
    # near it; from min_shade (0.2) of the occluder's colour on, fewer of its visible pixels
    # next to the occluder are taken for the occluder's shaded side
    lost = {}
    for ms in (0.0, 0.2):
        rng = np.random.default_rng(6)
        det = OcclusionDetector(colours=ColourModel(min_shade=ms))
        kw = dict(albedo=(0.12, 0.08, 0.08), bg=(0.6, 0.55, 0.75))
        for g in (0.99, 1.0, 1.01):
            frame, obj, _, _ = _scene(rng, gain=g, **kw)
            det.learn(frame, obj)
        frame, obj, occ, back = _scene(rng, occluder=(100, 70, 20, 13), **kw)
        st = det.step(frame, obj | occ, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8))
        assert st.occluded and not (st.visible & occ).any()
        lost[ms] = int((obj & ~occ & ~st.visible).sum())
    assert lost[0.2] < 0.9 * lost[0.0], lost


def test_foreign_before_learning_and_shapes():
    cm = ColourModel()
    frame = np.zeros((10, 12, 3), np.uint8)
    mask = np.ones((10, 12), bool)
    fp = cm.foreign(frame, mask)
    assert isinstance(fp, ForeignPixels) and fp.fraction == 0.0 and not fp.pixels.any()
    with pytest.raises(RuntimeError):
        cm.distance2(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        cm.foreign(frame, np.ones((9, 12), bool))
    with pytest.raises(ValueError, match="expected"):
        cm.foreign(frame, mask, expected=np.ones((10, 11), bool))
    with pytest.raises(ValueError):
        cm.update(frame[..., 0], mask)


@pytest.mark.parametrize("kw", [dict(threshold=0.0), dict(band=-1.0), dict(min_blob=1.0), dict(reach=-1.0),
                                dict(min_pixels=2), dict(min_shade=1.0), dict(min_shade=-0.1), dict(cone=0.0),
                                dict(cone_floor=-1.0), dict(highlight=0.0), dict(min_body=0.0),
                                dict(highlight_inside=0.0), dict(highlight_inside=1.5)])
def test_colour_model_rejects_bad_options(kw):
    with pytest.raises(ValueError):
        ColourModel(**kw)


@pytest.mark.parametrize("kw", [dict(on_fraction=0.0), dict(off_fraction=0.5), dict(hold=0), dict(min_kept=2.0)])
def test_detector_rejects_bad_options(kw):
    with pytest.raises(ValueError):
        OcclusionDetector(**kw)
    with pytest.raises(TypeError):
        OcclusionDetector(colours="red")


def test_highlight_distance_is_zero_on_the_objects_clipped_highlights():
    rng = np.random.default_rng(7)
    cm = ColourModel()
    frame, obj, _, _ = _scene(rng, albedo=(0.2, 0.5, 0.8))
    assert cm.update(frame, obj)
    mu = cm.mean
    lit = np.stack([np.minimum(a * mu + b, 1.0) for a, b in ((0.6, 0.0), (1.0, 0.2), (1.5, 0.4), (2.0, 0.9))])
    assert np.allclose(cm.highlight_distance(lit), 0.0, atol=2e-3)
    assert cm.highlight_distance(np.ones((1, 3)))[0] == 0.0  # blown out: every channel clipped
    # a grey, another hue, the body colour in deep shade (a < min_body): off
    off = cm.highlight_distance(np.stack([np.full(3, 0.5), np.array([0.8, 0.7, 0.1]), 0.2 * mu]))
    assert (off > 12 / 255).all(), off * 255
    # uint8 and float colours agree; shapes are checked
    u8 = np.array([[40, 120, 250]], np.uint8)
    assert np.allclose(cm.highlight_distance(u8), cm.highlight_distance(u8 / 255.0))
    with pytest.raises(ValueError):
        cm.highlight_distance(np.zeros((3, 2)))
    with pytest.raises(RuntimeError):
        ColourModel().highlight_distance(u8)


def _highlight_run(expected_margin, *, occluder=None, occ_rgb=(0.2, 0.7, 0.3)):
    """A blue object learnt without highlights, then lit so that a clipped highlight runs
    along it; ``expected`` its outline grown by ``expected_margin`` px (None: not given)."""
    rng = np.random.default_rng(8)
    kw = dict(albedo=(0.2, 0.5, 0.8), light=(-0.1, -0.6))
    det = OcclusionDetector()
    for g in (0.99, 1.0, 1.01):
        frame, obj, _, _ = _scene(rng, gain=g, **kw)
        assert det.learn(frame, obj)
    frame, obj, occ, back = _scene(rng, specular=1.2, occluder=occluder, occ_rgb=occ_rgb, **kw)
    expected = None
    if expected_margin is not None:
        k = 2 * expected_margin + 1
        expected = cv2.dilate(obj.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    st = det.step(frame, obj | occ, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8),
                  expected=expected)
    return st, obj, occ


def test_a_highlight_inside_the_objects_outline_is_no_occluder():
    """A link turning its side to the light: a clipped highlight appears along it, off the
    colour model learnt without it. Without the expected outline it is taken for an
    occluder; inside the outline and of the object's highlight colours it is not."""
    st, obj, _ = _highlight_run(None)
    assert st.occluded and st.fraction > 0.01, st.fraction
    st, obj, _ = _highlight_run(3)
    assert not st.occluded and st.fraction == 0.0, st.fraction
    assert (st.mask == obj).all()


@pytest.mark.parametrize("occ_rgb", [(0.5, 0.5, 0.5), (0.55, 0.75, 1.0)])
def test_an_occluder_is_found_with_the_highlight_test(occ_rgb):
    """With the expected outline given: a grey occluder (on the highlights' white edge, but
    not lit body colour) and a light blue one (the object's highlight colour, but reaching
    beyond its outline) are still occluders."""
    st, obj, occ = _highlight_run(3, occluder=(100, 80, 18, 16), occ_rgb=occ_rgb)
    assert st.occluded
    assert not (st.visible & occ).any()
    # the highlight is neither cut out with the occluder nor grown over from it
    assert (st.visible & obj & ~occ).sum() > 0.95 * (obj & ~occ).sum()
    # without the outline the highlight joins the occluder, and the two cover so much of
    # the silhouette that it is kept whole
    st, obj, occ = _highlight_run(None, occluder=(100, 80, 18, 16), occ_rgb=occ_rgb)
    assert (st.visible & occ).any() or (st.visible & obj & ~occ).sum() < 0.95 * (obj & ~occ).sum()


def test_an_occluders_dark_side_is_cut_where_no_object_is_expected():
    """A large teal occluder lit only along its top, next to a blue object: only that lit
    patch is foreign, and its dark side is close to the object's colours. Its growth is
    bounded by the patch's size; where the object is not expected it goes on over the
    occluder's own shades as far as they are connected."""
    kept = {}
    for given in (False, True):
        rng = np.random.default_rng(9)
        kw = dict(albedo=(0.2, 0.5, 0.8))
        det = OcclusionDetector()
        for g in (0.99, 1.0, 1.01):
            frame, obj, _, _ = _scene(rng, gain=g, **kw)
            det.learn(frame, obj)
        teal = np.array([0.1, 0.7, 0.7])
        frame, obj, occ, back = _scene(rng, occluder=(100, 80, 26, 20), occ_rgb=teal, **kw)
        yy = np.mgrid[0:H, 0:W][0]
        shade = np.clip(1.0 - (yy - 62) / 12.0, 0.3, 1.0)  # lit near the object, dark below
        f = frame.astype(np.float64) / 255
        f[occ] = teal[None] * shade[occ][:, None] + rng.normal(0, 4 / 255, (int(occ.sum()), 3))
        frame = np.clip(np.rint(f * 255), 0, 255).astype(np.uint8)
        expected = cv2.dilate(obj.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool) if given else None
        st = det.step(frame, obj | occ, background=np.clip(np.rint(back * 255), 0, 255).astype(np.uint8),
                      expected=expected)
        assert st.occluded
        kept[given] = float((st.visible & occ & ~obj).sum()) / (occ & ~obj).sum()
        assert (st.visible & obj & ~occ).sum() > 0.95 * (obj & ~occ).sum()
    assert kept[False] > 0.5 and kept[True] < 0.05, kept
