"""Synthetic images for the io tests (independent of the library's code)."""

import numpy as np
import pytest


def supersampled(inside, h, w, ss=8):
    """Coverage fraction of each pixel by the set ``inside(X, Y)`` (pixel centres at ints)."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    X = xx[:, :, None, None] + o[None, None, None, :]
    Y = yy[:, :, None, None] + o[None, None, :, None]
    return inside(X, Y).mean(axis=(2, 3))


def disk(cx, cy, r):
    return lambda X, Y: (X - cx) ** 2 + (Y - cy) ** 2 <= r * r


def box(cx, cy, a, b, theta=0.0):
    """Rectangle of half sides a (along theta) and b, centred at (cx, cy)."""
    c, s = np.cos(theta), np.sin(theta)

    def inside(X, Y):
        u = (X - cx) * c + (Y - cy) * s
        v = -(X - cx) * s + (Y - cy) * c
        return (np.abs(u) <= a) & (np.abs(v) <= b)

    return inside


def union(*sets):
    return lambda X, Y: np.logical_or.reduce([f(X, Y) for f in sets])


def blur(img, sigma):
    """Separable Gaussian blur (numpy only), edge-replicated."""
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    p = np.pad(img, r, mode="edge")
    p = np.apply_along_axis(lambda v: np.convolve(v, k, mode="valid"), 0, p)
    return np.apply_along_axis(lambda v: np.convolve(v, k, mode="valid"), 1, p)


def render_scene(
    inside,
    *,
    h=120,
    w=160,
    obj=(0.9, 0.85, 0.8),
    bg0=(0.15, 0.18, 0.2),
    bg1=(0.3, 0.3, 0.35),
    vignette=0.25,
    shadow=0.3,
    noise=4 / 255,
    seed=0,
):
    """Object on a shaded (gradient + vignette) background with a soft shadow and noise.

    Returns (uint8 RGB image, true mask = coverage > 0.5, coverage)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    t = (0.7 * xx / w + 0.3 * yy / h)[..., None]
    bg = np.asarray(bg0) * (1 - t) + np.asarray(bg1) * t
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    bg = bg * (1 - vignette * r2)[..., None]
    cov = supersampled(inside, h, w)
    dx, dy = int(round(0.05 * w)), int(round(0.06 * h))
    shifted = np.zeros_like(cov)
    shifted[dy:, dx:] = cov[: h - dy, : w - dx]
    sh = blur(shifted, 0.025 * w)
    bg = bg * (1 - shadow * sh)[..., None]
    img = bg * (1 - cov[..., None]) + np.asarray(obj) * cov[..., None]
    img = img + rng.normal(0.0, noise, img.shape)
    return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8), cov > 0.5, cov


@pytest.fixture
def scene():
    return render_scene


@pytest.fixture
def shapes():
    return {"disk": disk, "box": box, "union": union, "coverage": supersampled}
