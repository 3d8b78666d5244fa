"""The object's colour model: tells the object's pixels from an occluder's inside a silhouette.

The silhouette of :mod:`~torch_artseg.io.silhouette` is everything that differs from
the background, so an occluder in front of the object joins it. The object's colour
(mean and covariance in RGB, shading included) is learnt from the pixels labelled as
parts in earlier frames; silhouette pixels far from it in Mahalanobis distance are
taken for an occluder (or another object) and removed.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ColourModel"]


class ColourModel:
    """Running Gaussian model of the object's RGB colour.

    Args:
        rate: weight of each new frame in the running mean/covariance (default 0.3).
        threshold: squared Mahalanobis distance above which a pixel is not the object
            (default 50, far in the tail of chi-square with 3 dof: shading and noise stay in).
        min_pixels: pixels needed to (re)estimate the model (default 50).
    """

    def __init__(self, *, rate: float = 0.3, threshold: float = 50.0, min_pixels: int = 50) -> None:
        if not 0 < rate <= 1:
            raise ValueError(f"rate: expected in (0, 1], got {rate}")
        self.rate, self.threshold, self.min_pixels = rate, threshold, min_pixels
        self.mean: np.ndarray | None = None
        self.cov: np.ndarray | None = None

    @property
    def ready(self) -> bool:
        return self.mean is not None

    def update(self, frame: np.ndarray, object_pixels: np.ndarray) -> None:
        """Learn from ``frame (H, W, 3) uint8`` at ``object_pixels (H, W) bool``."""
        px = frame[object_pixels].astype(np.float64) / 255.0
        if len(px) < self.min_pixels:
            return
        m = px.mean(0)
        c = np.cov(px.T) + np.eye(3) * (2.0 / 255.0) ** 2
        if self.mean is None:
            self.mean, self.cov = m, c
        else:
            a = self.rate
            self.mean = (1 - a) * self.mean + a * m
            self.cov = (1 - a) * self.cov + a * c

    def object_mask(self, frame: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``mask`` without the pixels whose colour is not the object's (unchanged until learnt)."""
        if self.mean is None:
            return mask
        ys, xs = np.nonzero(mask)
        px = frame[ys, xs].astype(np.float64) / 255.0 - self.mean
        d2 = np.einsum("ni,ij,nj->n", px, np.linalg.inv(self.cov), px)
        out = mask.copy()
        out[ys[d2 > self.threshold], xs[d2 > self.threshold]] = False
        return out
