"""Split criteria of the active part decomposition (seed §3, DESIGN.md §3).

All three are needed to split a part:

1. **error of fit**: the rms distance of the part's data to the part fitted with
   global deformations only has grown above its own baseline (the rms of the
   part's first frames), by a margin relative to the part's half-width;
2. **bending**: the magnitude of the bending angle ``b0 (b2 - b1)`` and its rate
   of change over recent frames are above thresholds;
3. **kink**: the data's first derivative (the contour's tangent direction) is
   discontinuous inside the bending zone: the turning of the contour within a
   window of about one half-width is a large fraction of the whole bend. A
   smoothly bending elastic object spreads its turning over the bend's length
   and never passes this test; an articulated one concentrates it at the joint.

Thresholds are relative to the part's size (half-width ``a0 a1``), never pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import torch
from torch import Tensor

from .._checks import check_floating, check_shape

__all__ = ["SplitThresholds", "CriteriaReport", "contour_turning", "kink_profile", "kink_strength", "strongest_kink",
           "kink_threshold", "is_misfit", "evaluate_split"]


@dataclass(frozen=True)
class SplitThresholds:
    """Thresholds of the three criteria (angles in radians, others relative to size).

    error_margin: criterion 1 holds when ``rms > error_ratio * baseline + error_margin * half_width``.
    bend_angle / bend_rate: criterion 2 holds when ``|theta| >= bend_angle`` and its mean
    absolute change per frame over ``rate_window`` frames is ``>= bend_rate``.
    kink_window: turning window, in half-widths; kink_min / kink_fraction: criterion 3 holds when
    the largest turning in the bending zone is ``>= max(kink_min, kink_fraction * |theta|)``.
    tip_margin: data within this many half-widths of the part's ends are not examined for kinks.
    kink_window_wide: a second, wider turning window, in half-widths (default 2.0; None:
    one window only): a datum's kink strength is the smaller of its turnings over both.
    A corner turns the contour by its whole angle over either window; the jitter of a
    noisy or ragged outline, which turned a straight edge by 6-10 degrees over one
    half-width (about the 9-degree floor, so that any change to an elastic rod's silhouette
    could split it), averages out over two.
    misfit_error / misfit_ratio: criterion 2 also holds when the error of fit is far beyond
    the baseline, ``rms > misfit_ratio * baseline + misfit_error * half_width`` (default
    2 and 0.15; None: never): a part over two bends of opposite signs (a Z) fits them with
    one bend that cancels (a net 8.6 degrees for bends of -22 and +23 degrees, under
    bend_angle, with an rms 14 times its baseline), and a bend that ended before the part
    could split has no rate. Criteria 1 and 3 still hold as usual.
    """

    error_ratio: float = 1.1
    error_margin: float = 0.01
    bend_angle: float = math.radians(10.0)
    bend_rate: float = math.radians(0.3)
    rate_window: int = 3
    kink_window: float = 1.0
    kink_min: float = math.radians(9.0)
    kink_fraction: float = 0.5
    tip_margin: float = 1.5
    kink_window_wide: float | None = 2.0
    misfit_error: float | None = 0.15
    misfit_ratio: float = 2.0


class CriteriaReport(NamedTuple):
    """Outcome of :func:`evaluate_split` for one part.

    error, bending, kink: whether each criterion holds; split: all three;
    rms, baseline: error of fit now and its baseline; theta: bending angle
    (radians); rate: mean |d theta| per frame; turning: the largest turning in
    the bending zone (radians); kink_y: model-frame y (undeformed) of that datum.
    """

    error: bool
    bending: bool
    kink: bool
    split: bool
    rms: float
    baseline: float
    theta: float
    rate: float
    turning: float
    kink_y: float


def contour_turning(points: Tensor, window: float) -> Tensor:
    """Turning angle of a closed, ordered contour over an arc window.

    For each point ``p_i`` the angle between the chord to the point ``window``
    (arc length) ahead and the chord from the point ``window`` behind, in
    ``(-pi, pi]``: a sharp corner gives its full angle, a smooth curve of
    curvature ``k`` about ``k * window``.

    Args:
        points: ``(N, 2)`` ordered closed contour, roughly uniform spacing.
        window: arc length of each chord (same units as the points).

    Returns:
        ``(N,)`` signed turning angles (radians).
    """
    check_shape(points, ("N", 2), "points")
    check_floating(points, "points")
    N = points.shape[0]
    if N < 8:
        raise ValueError(f"points: expected at least 8 contour points, got {N}")
    seg = (torch.roll(points, -1, 0) - points).norm(dim=-1)
    spacing = float(seg.mean().clamp_min(1e-12))
    k = int(min(max(1, round(window / spacing)), N // 4))
    fwd = torch.roll(points, -k, 0) - points
    bwd = points - torch.roll(points, k, 0)
    cross = bwd[:, 0] * fwd[:, 1] - bwd[:, 1] * fwd[:, 0]
    dot = (bwd * fwd).sum(-1)
    return torch.atan2(cross, dot)


def kink_profile(points: Tensor, model_y: Tensor, *, b1: float, b2: float, half_length: float,
                 half_width: float, thresholds: SplitThresholds = SplitThresholds(),
                 weights: Tensor | None = None, side: Tensor | None = None) -> Tensor:
    """Kink strength of each datum of a part: its |turning| inside the part's bending zone.

    Args:
        points: ``(N, 2)`` the object's ordered contour.
        model_y: ``(N,)`` undeformed model-frame y of each datum's nearest model point.
        b1, b2: the bending zone; half_length, half_width: the part's ``a0 a2`` and ``a0 a1``.
        weights: ``(N,)`` the part's force weights; data with weight < 0.5 are ignored.
        side: optional ``(N,)`` bool, which side of the part's axis each datum is on. Given,
            a kink must show on both sides at about the same place (within a half-width
            along the axis): a joint turns the contour on its inner and its outer side, a
            ragged stretch of one edge (a noisy, shaded side) does not. The strength is
            then the smaller of the two sides' turnings.

    Returns:
        ``(N,)`` strengths (radians); ``-1`` for data outside the zone (all ``-1`` when no
        datum is in it, or, with ``side``, when one side has none).
    """
    w = thresholds.kink_window * half_width
    turn = contour_turning(points, w).abs()
    if thresholds.kink_window_wide is not None:
        turn = torch.minimum(turn, contour_turning(points, thresholds.kink_window_wide * half_width).abs())
    lo = max(b1 - half_width, -half_length + thresholds.tip_margin * half_width)
    hi = min(b2 + half_width, half_length - thresholds.tip_margin * half_width)
    inside = (model_y >= lo) & (model_y <= hi)
    if weights is not None:
        inside = inside & (weights >= 0.5)
    t = turn.masked_fill(~inside, -1.0)
    if side is not None:
        # for each datum, the strongest turning on the other side within a half-width of it
        # along the axis; the kink's strength is the smaller of the two
        a, b = inside & side, inside & ~side
        if not (bool(a.any()) and bool(b.any())):
            return torch.full_like(t, -1.0)
        near = (model_y[:, None] - model_y[None, :]).abs() <= half_width
        other = torch.where(side[:, None], b[None, :], a[None, :]) & near
        best = torch.where(other, t[None, :], torch.full_like(t[None, :], -1.0)).amax(-1)
        t = torch.minimum(t, best).masked_fill(~inside, -1.0)
    return t


def kink_strength(points: Tensor, model_y: Tensor, *, b1: float, b2: float, half_length: float,
                  half_width: float, thresholds: SplitThresholds = SplitThresholds(),
                  weights: Tensor | None = None, side: Tensor | None = None) -> tuple[float, float]:
    """Largest kink strength of :func:`kink_profile` (same arguments) and where it is.

    Returns:
        ``(turning, y)``: the largest absolute turning (radians) and the model y there
        (``(0.0, nan)`` when no datum is in the zone).
    """
    t = kink_profile(points, model_y, b1=b1, b2=b2, half_length=half_length, half_width=half_width,
                     thresholds=thresholds, weights=weights, side=side)
    return strongest_kink(t, model_y)


def strongest_kink(profile: Tensor, model_y: Tensor) -> tuple[float, float]:
    """``(turning, y)``: the largest strength of a :func:`kink_profile` ``(N,)`` and the
    model y ``(N,)`` there; ``(0.0, nan)`` when the profile holds no datum of the zone."""
    i = int(profile.argmax())
    if float(profile[i]) < 0.0:
        return 0.0, float("nan")
    return float(profile[i]), float(model_y[i])


def kink_threshold(theta: float, thresholds: SplitThresholds = SplitThresholds()) -> float:
    """The turning (radians) that criterion 3 needs for a part bent by ``theta``."""
    return max(thresholds.kink_min, thresholds.kink_fraction * abs(theta))


def is_misfit(rms: float, baseline: float, half_width: float, thresholds: SplitThresholds = SplitThresholds()) -> bool:
    """Whether an error of fit ``rms`` is far beyond its ``baseline``:
    ``rms > misfit_ratio * baseline + misfit_error * half_width`` (False when
    ``thresholds.misfit_error`` is None); see :class:`SplitThresholds`."""
    th = thresholds
    return th.misfit_error is not None and rms > th.misfit_ratio * baseline + th.misfit_error * half_width


def evaluate_split(*, rms: float, baseline: float, theta_history: Sequence[float], half_width: float,
                   turning: float, kink_y: float, thresholds: SplitThresholds = SplitThresholds(),
                   misfit_bend: bool = True, misfit_baseline: float | None = None) -> CriteriaReport:
    """Combine the three criteria for one part (see the module docstring).

    Args:
        rms: error of fit now (global deformations only); baseline: the part's baseline rms.
        theta_history: bending angles of the part's recent frames, oldest first (radians);
            the last one is now.
        half_width: ``a0 a1`` of the part; turning, kink_y: from :func:`kink_strength`.
        misfit_bend: whether a misfit far beyond the baseline (``thresholds.misfit_error``)
            may stand for criterion 2 (default True; the tracker passes False in frames known
            to be occluded, whose contour the occluder cuts).
        misfit_baseline: the baseline that misfit is measured from (default None:
            ``baseline``). The tracker passes a part's own here and, to criterion 1, the
            lower of its own and its parent's (``TrackerOptions.inherit_baseline``): the
            misfit marks a fit that broke down from where the part had settled.

    Returns:
        :class:`CriteriaReport`.
    """
    th = thresholds
    theta = float(theta_history[-1]) if len(theta_history) else 0.0
    err = rms > th.error_ratio * baseline + th.error_margin * half_width
    hist = list(theta_history)[-(th.rate_window + 1):]
    rate = (abs(hist[-1] - hist[0]) / (len(hist) - 1)) if len(hist) >= 2 else 0.0
    bend = abs(theta) >= th.bend_angle and rate >= th.bend_rate
    if not bend and misfit_bend:
        bend = is_misfit(rms, baseline if misfit_baseline is None else misfit_baseline, half_width, th)
    kink = turning >= kink_threshold(theta, th)
    return CriteriaReport(bool(err), bool(bend), bool(kink), bool(err and bend and kink), float(rms),
                          float(baseline), theta, float(rate), float(turning), float(kink_y))
