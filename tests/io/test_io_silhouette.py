import cv2
import numpy as np
import pytest

from torch_artseg.io import InputError, Segmenter, extract_contour, foreground_score, segment_foreground


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def _articulated(shapes, dx=0.0, bend=0.0):
    """Two rectangles joined at an elbow plus a round end: an articulated-looking object."""
    return shapes["union"](
        shapes["box"](60.3 + dx, 62.2, 28.0, 7.5, -0.15),
        shapes["box"](98.0 + dx, 70.1 + 10 * bend, 24.0, 6.5, 0.6 + bend),
        shapes["disk"](40.2 + dx, 58.0, 11.3),
    )


CASES = {
    "bright_on_dark_gradient": dict(obj=(0.9, 0.85, 0.8), bg0=(0.12, 0.15, 0.18), bg1=(0.3, 0.3, 0.35)),
    "dark_on_bright": dict(obj=(0.08, 0.08, 0.1), bg0=(0.85, 0.85, 0.82), bg1=(0.65, 0.68, 0.72)),
    "coloured_same_brightness": dict(obj=(0.75, 0.25, 0.2), bg0=(0.45, 0.45, 0.45), bg1=(0.35, 0.4, 0.45)),
    "blue_on_green": dict(obj=(0.2, 0.3, 0.8), bg0=(0.2, 0.6, 0.3), bg1=(0.25, 0.5, 0.3)),
    # background brightness spans more than the object's contrast: needs the shading model
    "strong_gradient_vignette": dict(
        obj=(0.85, 0.75, 0.3), bg0=(0.1, 0.1, 0.12), bg1=(0.75, 0.75, 0.75), vignette=0.4
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_segment_foreground_iou(case, scene, shapes):
    img, truth, _ = scene(_articulated(shapes), noise=4 / 255, shadow=0.3, seed=1, **CASES[case])
    mask = segment_foreground(img)
    assert mask.dtype == bool and mask.shape == truth.shape
    assert iou(mask, truth) >= 0.97
    # the soft shadow (down-right of the object) stays background
    assert (mask & ~truth).sum() < 0.02 * truth.sum()


def test_no_shadow_no_noise_and_grayscale(scene, shapes):
    img, truth, _ = scene(_articulated(shapes), noise=0.0, shadow=0.0)
    assert iou(segment_foreground(img), truth) >= 0.98
    gray = img.mean(axis=2).round().astype(np.uint8)
    assert iou(segment_foreground(gray), truth) >= 0.97


def test_object_touching_border(scene, shapes):
    inside = shapes["union"](shapes["box"](20.0, 60.3, 35.0, 8.2, 0.1), shapes["disk"](60.0, 62.0, 14.0))
    img, truth, _ = scene(inside, seed=4)
    assert iou(segment_foreground(img), truth) >= 0.97


def test_segmenter_sequence_reuses_model(scene, shapes):
    seg = Segmenter()
    for k in range(5):
        img, truth, _ = scene(_articulated(shapes, dx=3.0 * k, bend=0.1 * k), seed=10 + k)
        r = seg.segment(img, name=f"{k:04d}.png")
        assert iou(r.mask, truth) >= 0.97
        assert r.background.shape == img.shape and r.background.dtype == np.float32
        assert r.noise.shape == (3,)
        # the noise estimate is close to the rendered sigma (4 grey levels)
        assert np.all(np.abs(r.noise * 255 - 4.0) < 1.0)
    # the state carries over: a fresh segmenter gives (nearly) the same mask
    fresh = segment_foreground(img)
    assert iou(fresh, r.mask) >= 0.99
    # a scene cut (other background and object colours) is detected and refitted
    img, truth, _ = scene(_articulated(shapes), seed=20, **CASES["dark_on_bright"])
    assert iou(seg(img), truth) >= 0.97
    # a frame without object raises, and the next good frame is still segmented
    empty, _, _ = scene(lambda X, Y: np.zeros(X.shape, bool), seed=21, **CASES["dark_on_bright"])
    with pytest.raises(InputError):
        seg(empty)
    img, truth, _ = scene(_articulated(shapes, dx=5.0), seed=22, **CASES["dark_on_bright"])
    assert iou(seg(img), truth) >= 0.97


def test_score_subpixel_edge(scene, shapes):
    cx, cy, rad = 78.3, 61.6, 30.4
    img, truth, _ = scene(shapes["disk"](cx, cy, rad), shadow=0.0, seed=2)
    s = foreground_score(img)
    assert s.dtype == np.float32 and s.shape == truth.shape
    assert s.min() >= 0.0 and s.max() <= 1.0
    assert np.mean(s[truth] > 0.5) > 0.97
    p = extract_contour(segment_foreground(img), score=s)
    err = np.hypot(p[:, 0] - cx, p[:, 1] - cy) - rad
    assert np.abs(err).max() < 0.4
    assert np.sqrt(np.mean(err**2)) < 0.15


def test_errors(scene, shapes):
    flat = np.full((60, 80, 3), 120, np.uint8)
    with pytest.raises(InputError, match="no object"):
        segment_foreground(flat)
    empty, _, _ = scene(lambda X, Y: np.zeros(X.shape, bool), seed=3)
    with pytest.raises(InputError, match=r"no object found in frame 0007\.png"):
        segment_foreground(empty, name="0007.png")
    big, _, _ = scene(shapes["box"](80.0, 60.0, 70.0, 52.0), seed=3)
    with pytest.raises(InputError, match="cover"):
        segment_foreground(big, max_area=0.5)
    with pytest.raises(TypeError, match="uint8"):
        segment_foreground(flat.astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        segment_foreground(np.zeros((60, 80, 4), np.uint8))
    with pytest.raises(ValueError, match="shadow_ratio"):
        Segmenter(shadow_ratio=1.5)
    with pytest.raises(ValueError, match="deep_shadow_ratio"):
        Segmenter(deep_shadow_ratio=0.8)  # above shadow_ratio (0.6)
    with pytest.raises(ValueError, match="max_shadow_fraction"):
        Segmenter(max_shadow_fraction=1.0)
    with pytest.raises(ValueError, match="rim_gap"):
        Segmenter(rim_gap=-1.0)


def test_faint_shaded_side_joins_the_object():
    """A bar whose lower half is shaded down to a few noise levels above the background:
    the hysteresis recovers it (no user mask), and turning it off loses it."""
    rng = np.random.default_rng(5)
    h, w = 120, 160
    bg = np.full((h, w, 3), 0.2)
    img = bg.copy()
    yy, xx = np.mgrid[0:h, 0:w]
    bar = (np.abs(yy - 60) <= 10) & (xx > 20) & (xx < 140)
    shade = np.clip((70 - yy) / 20.0, 0.0, 1.0)  # bright top, faint bottom
    img[bar] = 0.2 + (0.06 + 0.5 * shade[bar])[:, None] * np.array([1.0, 0.7, 0.4])
    img = np.clip(img + rng.normal(0, 4 / 255, img.shape), 0, 1)
    frame = (img * 255).round().astype(np.uint8)
    with_h = Segmenter().segment(frame).mask
    without = Segmenter(weak_threshold=None).segment(frame).mask
    recall = lambda m: (m & bar).sum() / bar.sum()  # noqa: E731
    assert recall(with_h) > recall(without) + 0.05
    assert recall(with_h) > 0.9
    assert (with_h & ~bar).sum() < 0.03 * bar.sum()


def test_adjacent_edge_contrast_follows_a_dark_rim():
    """A bar brighter in its middle than at its rim (a shaded cylinder): relative to the
    contrast just inside the edge, the silhouette keeps the rim; relative to the interior
    average it loses some of it."""
    rng = np.random.default_rng(2)
    h, w = 100, 160
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 9.0
    d = np.abs(yy - 50.0)
    inside = (d <= r) & (xx > 20) & (xx < 140)
    profile = np.sqrt(np.clip(1.0 - (d / r) ** 2, 0.0, 1.0))  # Lambertian-like: dark at the rim
    img = np.full((h, w, 3), 0.15)
    img[inside] = 0.15 + (0.05 + 0.6 * profile[inside])[:, None] * np.array([1.0, 0.8, 0.6])
    img = cv2.GaussianBlur(img, (0, 0), 1.0)  # optics: a blurred edge
    img = np.clip(img + rng.normal(0, 3 / 255, img.shape), 0, 1)
    frame = (img * 255).round().astype(np.uint8)
    wide = Segmenter(weak_threshold=None).segment(frame).mask
    adj = Segmenter(weak_threshold=None, edge_contrast="adjacent").segment(frame).mask
    rec = lambda m: (m & inside).sum() / inside.sum()  # noqa: E731
    assert rec(adj) > rec(wide)
    assert (adj & ~inside).sum() < 0.05 * inside.sum()
    with pytest.raises(ValueError, match="edge_contrast"):
        Segmenter(edge_contrast="max")


def _shaded_cylinder(bg_rgb, albedo, *, ambient=0.3, light=(0.0, -0.5), seed=0, noise=4 / 255, blur=0.7):
    """A horizontal cylinder (radius 8 px) lit by one directional light: Lambert shading, so
    the side away from the light falls to ``ambient * albedo`` at the rim."""
    rng = np.random.default_rng(seed)
    h, w = 100, 160
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 8.0
    t = (yy - 50.0) / r
    inside = (np.abs(t) < 1.0) & (xx > 20) & (xx < 140)
    ny, nz = np.clip(t, -1, 1), np.sqrt(np.clip(1 - t * t, 0, 1))
    lx, ly = light
    lz = np.sqrt(max(0.0, 1 - lx * lx - ly * ly))
    ndl = np.clip(ny * ly + nz * lz, 0.0, 1.0)
    img = np.empty((h, w, 3))
    img[:] = bg_rgb
    img[inside] = np.asarray(albedo) * (ambient + (1 - ambient) * ndl[inside])[:, None]
    img = cv2.GaussianBlur(img, (0, 0), blur)
    img = np.clip(img + rng.normal(0, noise, img.shape), 0, 1)
    return (img * 255).round().astype(np.uint8), inside


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shaded_rim_recovers_the_dark_side(seed):
    """Lit from above, the cylinder's lower rim is its albedo times the ambient light, a few
    noise levels off a dark background of another hue: unmixed as shaded object (not as
    object-background blend), it joins the silhouette; the lit side's edge does not move."""
    frame, inside = _shaded_cylinder((0.2, 0.21, 0.13), (0.93, 0.73, 0.48), seed=seed)
    on = Segmenter().segment(frame).mask
    off = Segmenter(shaded_rim=False).segment(frame).mask
    rec = lambda m: (m & inside).sum() / inside.sum()  # noqa: E731
    spill = lambda m: (m & ~inside).sum() / inside.sum()  # noqa: E731
    assert rec(off) < 0.93  # the dark rim is lost without it
    assert rec(on) > rec(off) + 0.03
    assert rec(on) > 0.95
    assert spill(on) < 0.04
    upper = np.zeros_like(inside)
    upper[:50] = True  # the lit side: same edge
    assert ((on ^ off) & upper).sum() <= 0.01 * inside.sum()


def _jpeg(frame: np.ndarray, quality: int = 80) -> np.ndarray:
    """``frame`` through OpenCV's JPEG (4:2:0 chroma subsampling) and back."""
    _, enc = cv2.imencode(".jpg", frame[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(enc, cv2.IMREAD_COLOR)[..., ::-1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shaded_rim_step_keeps_a_jpeg_chroma_halo_out(seed):
    """A light-blue cylinder on a dark background, lit from above, through JPEG: the
    chroma, kept at half resolution, tints the 2-3 background pixels beyond the sharp lit
    edge with the object's hue at the background's brightness, which the colour test
    unmixes as a deep shade of the object. Each of them carries little of its inner
    neighbours' difference from the background (``shaded_rim_step``): left out, the lit
    side's edge stays where it is, while the dark side's rim is still taken back. Off by
    default."""
    frame, inside = _shaded_cylinder((0.11, 0.12, 0.09), (0.5, 0.68, 0.74), ambient=0.2, seed=seed)
    frame = _jpeg(frame)
    upper = np.zeros_like(inside)
    upper[:50] = True  # the lit side
    n = inside.sum()
    old = Segmenter().segment(frame).mask
    new = Segmenter(shaded_rim_step=0.3).segment(frame).mask
    off = Segmenter(shaded_rim=False).segment(frame).mask
    assert (old & ~inside & upper).sum() > 0.12 * n  # the halo, without the step test
    assert (new & ~inside & upper).sum() < 0.04 * n
    assert (new & ~inside).sum() < 0.06 * n
    assert (inside & ~off & ~upper).sum() > 0.10 * n  # the dark rim, lost without the colour test
    assert (inside & ~new & ~upper).sum() < 0.01 * n  # ... kept with the step test
    np.testing.assert_array_equal(old, Segmenter(shaded_rim_step=None).segment(frame).mask)
    for bad in (0.0, 1.0, -0.3):
        with pytest.raises(ValueError, match="shaded_rim_step"):
            Segmenter(shaded_rim_step=bad)


def test_shaded_rim_off_when_the_object_has_the_background_hue():
    """A grey cylinder on a grey background: the shading line passes through the background
    colour, shade cannot be told from background by colour, and the colour test adds
    nothing; the profile test (``dark_rim``) takes part of the dark rim back, and nothing
    beyond the cylinder: by default apart from the mask (``Segmentation.rim``), with
    ``dark_rim_in_mask`` in it."""
    frame, inside = _shaded_cylinder((0.3, 0.3, 0.3), (0.9, 0.9, 0.9), seed=4)
    seg = Segmenter().segment(frame)
    colour_only = seg.mask  # the dark rim is not in the mask by default
    off = Segmenter(shaded_rim=False).segment(frame).mask
    assert (colour_only ^ off).sum() <= 0.005 * inside.sum()
    on = Segmenter(dark_rim_in_mask=True).segment(frame).mask
    assert (on & inside).sum() >= (off & inside).sum() + 0.04 * inside.sum()
    assert (on & ~inside).sum() <= 0.005 * inside.sum()
    assert seg.rim is not None and not (seg.rim & seg.mask).any()
    assert ((seg.mask | seg.rim) ^ on).sum() <= 0.002 * inside.sum()  # the same rim either way


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dark_rim_recovers_the_shaded_side_on_a_dark_background(seed):
    """A magenta cylinder on a near-black background, lit from above: its lower rim falls to
    the ambient light, and mixing with the background and shading give the same colours.
    Its profile does tell them apart (a rim pixel is nearly as bright as the pixel inside
    it, a blurred edge pixel much less): with ``dark_rim`` the rim is recovered, nothing
    spills, and the lit side's edge does not move. By default that rim is reported apart
    (``Segmentation.rim``) and the mask is the one without the test."""
    frame, inside = _shaded_cylinder((0.055, 0.055, 0.055), (0.95, 0.55, 0.95), ambient=0.12,
                                     light=(0.0, -0.8), seed=seed)
    on = Segmenter(dark_rim_in_mask=True).segment(frame).mask
    seg = Segmenter().segment(frame)
    off = Segmenter(dark_rim=None).segment(frame)
    assert off.rim is None
    np.testing.assert_array_equal(seg.mask, off.mask)  # the rim is not in the default mask
    assert ((seg.mask | seg.rim) ^ on).sum() <= 0.002 * inside.sum()
    off = off.mask
    rec = lambda m: (m & inside).sum() / inside.sum()  # noqa: E731
    spill = lambda m: (m & ~inside).sum() / inside.sum()  # noqa: E731
    assert rec(off) < 0.92
    assert rec(on) > rec(off) + 0.04
    assert spill(on) <= spill(off) + 0.01
    upper = np.zeros_like(inside)
    upper[:50] = True  # the lit side: same edge
    assert ((on ^ off) & upper).sum() <= 0.01 * inside.sum()
    with pytest.raises(ValueError, match="dark_rim"):
        Segmenter(dark_rim=1.0)


def test_shaded_rim_leaves_a_flat_blurred_edge():
    """An unshaded bar blurred by the optics: its edge pixels are object-background blends,
    so the rim growth adds nothing."""
    rng = np.random.default_rng(7)
    h, w = 100, 160
    img = np.full((h, w, 3), (0.15, 0.3, 0.2))
    inside = np.zeros((h, w), bool)
    inside[40:60, 20:140] = True
    img[inside] = (0.8, 0.5, 0.3)
    img = np.clip(cv2.GaussianBlur(img, (0, 0), 1.2) + rng.normal(0, 4 / 255, img.shape), 0, 1)
    frame = (img * 255).round().astype(np.uint8)
    on = Segmenter().segment(frame).mask
    off = Segmenter(shaded_rim=False).segment(frame).mask
    assert (on ^ off).sum() <= 0.005 * inside.sum()


def _blotchy_scene(shapes, seed):
    """The articulated object on a background with blotches a quadratic cannot follow."""
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    field = cv2.resize(rng.normal(0.0, 1.0, (5, 7)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    bg = (0.45 + 0.06 * field)[..., None] * np.array([1.0, 0.95, 0.9])
    cov = shapes["coverage"](_articulated(shapes), h, w)[..., None]
    img = bg * (1 - cov) + np.array([0.75, 0.68, 0.66]) * cov + rng.normal(0.0, 4 / 255, (h, w, 3))
    return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8), cov[..., 0] > 0.5


@pytest.mark.parametrize("seed", [0, 1])
def test_local_background_follows_blotches(shapes, seed):
    """The polynomial's residual on the blotches is not noise: corrected locally, the noise
    scale is the sensor's and the silhouette holds the object and no blotch."""
    img, truth = _blotchy_scene(shapes, seed)
    on = Segmenter().segment(img)
    off = Segmenter(local_background=False).segment(img)
    true_noise = 4 / 255
    assert float(off.noise.max()) > 1.4 * true_noise  # the blotches inflate it
    assert abs(float(on.noise.mean()) - true_noise) < 0.3 * true_noise
    assert iou(on.mask, truth) >= 0.95
    assert (on.mask & ~truth).sum() < 0.03 * truth.sum()
    assert iou(on.mask, truth) >= iou(off.mask, truth) - 0.005


@pytest.mark.parametrize("case", ["dark_on_bright", "coloured_same_brightness", "blue_on_green"])
def test_a_deep_cast_shadow_stays_background(case, scene, shapes):
    # a shadow that takes up to half the background's light (brightness ratio down to about
    # 0.55, below shadow_ratio) and keeps its colour: only the deep test leaves it out
    img, truth, _ = scene(_articulated(shapes), noise=4 / 255, shadow=0.5, seed=1, **CASES[case])
    deep = segment_foreground(img)
    shallow = segment_foreground(img, deep_shadow_ratio=None)
    assert (shallow & ~truth).sum() > 0.1 * truth.sum()
    assert (deep & ~truth).sum() < 0.04 * truth.sum()
    assert (truth & ~deep).sum() < 0.02 * truth.sum()


def test_a_dark_object_of_the_background_colour_is_not_taken_for_shadow(scene, shapes):
    # grey on grey at half the brightness: every pixel of it passes the deep ratio test, but
    # the object's own shading and the background's darkening coincide: nothing is taken out
    img, truth, _ = scene(_articulated(shapes), noise=4 / 255, shadow=0.0, seed=1,
                          obj=(0.3, 0.3, 0.3), bg0=(0.6, 0.6, 0.6), bg1=(0.6, 0.6, 0.6), vignette=0.0)
    mask = segment_foreground(img)
    assert iou(mask, truth) >= 0.95


@pytest.mark.parametrize("case", list(CASES))
def test_the_deep_shadow_test_leaves_an_unshadowed_object_as_it_was(case, scene, shapes):
    # no shadow: a dark object's edge pixels (a mix of it and the background) look like the
    # background darkened, but stay: between the object and the background, more than half object
    img, truth, _ = scene(_articulated(shapes), noise=4 / 255, shadow=0.0, seed=1, **CASES[case])
    deep = segment_foreground(img)
    shallow = segment_foreground(img, deep_shadow_ratio=None)
    assert (deep ^ shallow).sum() <= 0.005 * truth.sum()


def test_keep_components_keeps_and_bridges_a_thin_strip_along_the_object():
    """A thin strip (2 px) running 3 px beside a thick body (half-thickness 8) is part of it
    (the shaded side beyond a band that looks like background); a blob as thick as the body
    at the same distance, and a strip farther than a half-thickness away, are not."""
    from torch_artseg.io.silhouette import _keep_components

    body = np.zeros((80, 120), np.uint8)
    body[30:47, 10:110] = 1  # 17 px thick: half-thickness about 8.5
    strip = body.copy()
    strip[26:28, 15:105] = 1  # 2 px thick, 3 px above it
    kept, big = _keep_components(strip, 0.2, 1.0, bridge=True)
    assert big == 17 * 100
    assert kept[26:28, 15:105].all() and kept[28:30, 20:100].all()  # the strip and the band between
    assert not kept[20:26].any() and not kept[28:30, :12].any()  # nothing beyond them
    off, _ = _keep_components(strip, 0.2, 0.0)  # rim_gap 0: dropped as before
    assert not off[:30].any()
    blob = body.copy()
    blob[10:27, 50:67] = 1  # as thick as the body, 3 px above it
    assert not _keep_components(blob, 0.4, 1.0, bridge=True)[0][:30].any()
    far = body.copy()
    far[17:19, 15:105] = 1  # 12 px above: farther than the half-thickness
    assert not _keep_components(far, 0.2, 1.0, bridge=True)[0][:30].any()


def _side_lit_rod(seed, *, r=8.0, elev=40.0, obj=(0.62, 0.61, 0.77), bg=(0.35, 0.37, 0.45), ss=4):
    """A capsule lit from the side: brighter than the background in the middle, darker on
    its shaded side, whose colour is close to the background's hue."""
    H, W = 120, 160
    yy, xx = (np.mgrid[0:H * ss, 0:W * ss] + 0.5) / ss - 0.5
    a, b = np.array([40.0, 50.0]), np.array([120.0, 50.0 + 80 * np.tan(0.3)])
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]])
    t = np.clip((xx - a[0]) * u[0] + (yy - a[1]) * u[1], 0, np.linalg.norm(b - a))
    inside = np.hypot(xx - a[0] - t * u[0], yy - a[1] - t * u[1]) <= r
    v = np.clip(((xx - a[0]) * n[0] + (yy - a[1]) * n[1]) / r, -1, 1)
    e = np.radians(elev)
    lam = np.clip(0.35 + 0.65 * (v * np.cos(e) + np.sqrt(1 - v * v) * np.sin(e) * 1.17), 0.15, 1.2)
    img = np.where(inside[..., None], lam[..., None] * np.array(obj), np.array(bg)).astype(np.float32)
    small = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    truth = cv2.resize(inside.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA) > 0.5
    noisy = small + np.random.default_rng(seed).normal(0, 4 / 255, small.shape)
    return np.clip(noisy * 255 + 0.5, 0, 255).astype(np.uint8), truth


@pytest.mark.parametrize("seed", [0, 1])
def test_a_side_lit_rods_shaded_side_is_not_cut_off(seed):
    # its shading crosses the background's brightness: a band looks like background, the
    # darker band beyond like a shadow, and the dark rim was cut off as a thin strip
    img, truth = _side_lit_rod(seed)
    on = segment_foreground(img)
    off = segment_foreground(img, rim_gap=0.0)
    assert (truth & ~off).sum() > 0.2 * truth.sum()
    assert (truth & ~on).sum() < 0.1 * truth.sum()
    assert (on & ~truth).sum() < 0.02 * truth.sum()


def test_components_touching():
    from torch_artseg.io.silhouette import components_touching

    m = np.zeros((20, 30), bool)
    m[2:8, 2:10] = True
    m[12:18, 15:28] = True
    seeds = np.zeros_like(m)
    seeds[5, 5] = True
    np.testing.assert_array_equal(components_touching(m, seeds), m & (np.arange(20)[:, None] < 10))
    seeds[0, 0] = True  # outside the mask: no component
    np.testing.assert_array_equal(components_touching(m, seeds), m & (np.arange(20)[:, None] < 10))
    assert not components_touching(np.zeros_like(m), seeds).any()
    with pytest.raises(ValueError, match="shape"):
        components_touching(m, seeds[:5])


def _onto_a_blotch(shapes, seed, *, frames=8, amp=0.07, bg=(0.30, 0.32, 0.36)):
    """A blue rod moving right onto a lighter, yellower blotch of the background (a smooth
    bump of 10 px sigma that a quadratic cannot follow): frames and true masks."""
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    bump = np.exp(-((xx - 118) ** 2 + (yy - 62) ** 2) / (2 * 10.0**2))
    back = np.array(bg) + amp * bump[..., None] * np.array([1.3, 1.0, 0.3])
    out, truths = [], []
    for t in range(frames):
        inside = shapes["box"](40.0 + 50.0 * t / (frames - 1), 60.3, 22.0, 6.5, 0.05)
        cov = shapes["coverage"](inside, h, w)[..., None]
        img = back * (1 - cov) + np.array([0.2, 0.45, 0.8]) * cov + rng.normal(0, 4 / 255, (h, w, 3))
        out.append(np.clip(np.rint(img * 255), 0, 255).astype(np.uint8))
        truths.append(cov[..., 0] > 0.5)
    return out, truths


@pytest.mark.parametrize("seed", [0, 1])
def test_background_memory_knows_a_blotch_the_object_moves_onto(shapes, seed):
    frames, truths = _onto_a_blotch(shapes, seed)
    extra = {}
    for memory in (0, 8):
        seg = Segmenter(background_memory=memory)
        for f in frames:
            mask = seg(f)
        extra[memory] = (mask & ~truths[-1]).sum() / truths[-1].sum()
        assert (truths[-1] & ~mask).sum() < 0.01 * truths[-1].sum()
    assert extra[0] > 0.1  # the blotch next to the rod's end was taken for object
    assert extra[8] < 0.03


def test_background_memory_is_dropped_on_a_scene_change(shapes):
    frames, _ = _onto_a_blotch(shapes, 0)
    seg = Segmenter()
    for f in frames:
        seg(f)
    assert seg._mem is not None
    other, truths = _onto_a_blotch(shapes, 1, amp=0.0, bg=(0.55, 0.45, 0.3))  # another scene, no blotch
    mask = seg(other[2])
    assert iou(mask, truths[2]) >= 0.95


@pytest.mark.parametrize("bad", [-1, True, 2.5])
def test_background_memory_validation(bad):
    with pytest.raises(ValueError, match="background_memory"):
        Segmenter(background_memory=bad)


def _textured_sequence(seed, *, frames=10, h=240, w=320, texture=0.05):
    """A rod swinging over a background of a gradient, blotches and fine texture (noise of
    2 px correlation, ``texture`` in amplitude): frames, true masks and the true background."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ang, level = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 0.7)
    grad = level + 0.15 * ((xx - w / 2) * np.cos(ang) + (yy - h / 2) * np.sin(ang)) / w
    blotches = cv2.resize(rng.normal(0, 1, (6, 8)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.normal(0, 1, (h // 2, w // 2)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    back = (grad + 0.05 * blotches)[..., None] * rng.uniform(0.6, 1.0, 3) + texture * fine[..., None]
    obj = rng.uniform(0.05, 0.3, 3) if level > 0.5 else rng.uniform(0.6, 0.95, 3)
    out = []
    for t in range(frames):
        a = 0.3 * np.sin(2 * np.pi * t / frames)
        c, s = np.cos(a), np.sin(a)
        u = (xx - w / 2 - 10 * c) * c + (yy - h / 2) * s
        v = -(xx - w / 2 - 10 * c) * s + (yy - h / 2) * c
        cov = cv2.GaussianBlur(((np.abs(u) <= 40) & (np.abs(v) <= 8)).astype(np.float64), (0, 0), 0.7)[..., None]
        img = back * (1 - cov) + obj * cov + rng.normal(0, 4 / 255, (h, w, 3))
        out.append((np.clip(np.rint(img * 255), 0, 255).astype(np.uint8), cov[..., 0] > 0.5, back))
    return out


@pytest.mark.parametrize("seed", [4, 7])
def test_background_does_not_drift_on_a_textured_background(seed):
    """The locally corrected background learns from the pixels not flagged as shadow (the
    brighter half of a fine texture); the polynomial carried to the next frame is refitted
    on pixels chosen by their distance to the polynomial itself, so that bias does not pile
    up frame after frame (it rose by about a noise sigma in ten frames on these seeds)."""
    sigma = 4.0  # the rendered sensor noise, grey levels
    bias = []
    seg = Segmenter()
    for img, truth, back in _textured_sequence(seed):
        r = seg.segment(img)
        bias.append(255 * float((r.background[~truth] - back[~truth]).mean()))
        assert (truth & ~r.mask).sum() < 0.05 * truth.sum()
    assert max(bias) - bias[0] < 0.4 * sigma, bias


def _rod_and_a_light_blotch(shapes, seed, *, frames=1, sharp=False):
    """A rod on a gradient background with a light, smooth bump (sigma 14 px) at the
    bottom border that a quadratic cannot follow; with ``sharp`` a disk of about the bump's
    size and contrast, a separate object with a sharp edge, instead."""
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    back = (0.32 + 0.08 * xx / w)[..., None] * np.array([1.0, 0.93, 0.8])
    bump = np.exp(-((xx - 70) ** 2 + (yy - h) ** 2) / (2 * 14.0**2))[..., None]
    obj = np.array([0.2, 0.45, 0.85])
    out = []
    for t in range(frames):
        rod = shapes["coverage"](shapes["box"](80.0 + 2 * t, 40.3, 50.0, 9.0, 0.2), h, w)[..., None]
        if sharp:
            disk = shapes["coverage"](shapes["disk"](70.0, h - 1.0, 20.0), h, w)[..., None]
            img = back + 0.4 * disk * np.array([1.0, 0.93, 0.8])
        else:
            img = back + 0.4 * bump * np.array([1.0, 0.93, 0.8])
        img = img * (1 - rod) + obj * rod + rng.normal(0, 4 / 255, (h, w, 3))
        out.append((np.clip(np.rint(img * 255), 0, 255).astype(np.uint8), rod[..., 0] > 0.5))
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_a_light_blotch_with_a_soft_outline_is_not_object(shapes, seed):
    """Dropped on the first frame, the blotch is remembered as background, all of it: had
    only its fringe (below the contrast threshold) been remembered, the memory would have
    given it a sharp outline on the next frames, and it would have come back."""
    frames = _rod_and_a_light_blotch(shapes, seed, frames=10)
    for soft_edge in (None, 0.5):
        seg = Segmenter(soft_edge=soft_edge)
        extra = []
        for img, truth in frames:
            mask = seg(img)
            extra.append((mask & ~truth).sum() / truth.sum())
            assert (truth & ~mask).sum() < 0.02 * truth.sum()
        if soft_edge is None:
            assert min(extra) > 0.2  # the blotch is taken for a second object
        else:
            assert max(extra) < 0.02
    # a separate object of the same size and contrast with a sharp edge is kept
    (img, truth), = _rod_and_a_light_blotch(shapes, seed, sharp=True)
    mask = Segmenter().segment(img).mask
    assert (mask & ~truth).sum() > 0.8 * np.pi * 20.0**2 / 2


def test_soft_edge_validation():
    with pytest.raises(ValueError, match="soft_edge"):
        Segmenter(soft_edge=0.0)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_deep_shadow_next_to_a_light_object_on_a_dark_grey_background(scene, shapes, seed):
    """A shadow taking half of a dark grey background's light, next to a light lilac
    object: dark colours converge towards black, and the shadow lies only 1-2 noise units
    nearer the background's darkening than the object's own shading line."""
    img, truth, _ = scene(_articulated(shapes), noise=4 / 255, shadow=0.5, seed=seed,
                          obj=(0.72, 0.6, 0.78), bg0=(0.3, 0.28, 0.25), bg1=(0.26, 0.25, 0.23))
    strict = segment_foreground(img, deep_shadow_margin=3.0)
    mask = segment_foreground(img)
    assert (strict & ~truth).sum() > 0.08 * truth.sum()  # most of the shadow taken for object
    assert (mask & ~truth).sum() < 0.05 * truth.sum()
    assert (truth & ~mask).sum() < 0.01 * truth.sum()


def test_deep_shadow_margin_validation():
    with pytest.raises(ValueError, match="deep_shadow_margin"):
        Segmenter(deep_shadow_margin=-1.0)


def test_within_distance():
    from torch_artseg.io.silhouette import within_distance

    m = np.zeros((30, 40), bool)
    m[10, 12] = True
    m[20:23, 30:33] = True
    yy, xx = np.mgrid[0:30, 0:40]
    ys, xs = np.nonzero(m)
    d = np.hypot(xx[..., None] - xs, yy[..., None] - ys).min(-1)  # brute force
    for r in (0.0, 1.0, 2.5, 6.0):
        got = within_distance(m, r)
        # the precise distance transform is exact to rounding away from the boundary
        np.testing.assert_array_equal(got[np.abs(d - r) > 1e-3], (d <= r)[np.abs(d - r) > 1e-3])
    assert (within_distance(m, 0.0) == m).all()
    assert not within_distance(np.zeros_like(m), 3.0).any()
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="distance"):
            within_distance(m, bad)
    with pytest.raises(ValueError, match="mask"):
        within_distance(np.zeros((2, 3, 4), bool), 1.0)
