"""The per-frame state machine of active part decomposition (seed §3, DESIGN.md §3).

``fit -> monitor -> split -> fit two -> joint``, one frame at a time:

1. every live part is predicted by its pose Kalman filter (constant velocity);
   data outside every part's chi-square gate around its predicted contour exert
   no force (an occluder's edges) and a part whose data vanish coasts on its
   prediction;
2. all parts are fitted together to the frame's contour: each datum belongs to
   the part whose axis it is nearest (the seed's fixed / relocation zone data),
   except the *orphan* data around a joint, shared by the joint's two parts with
   the fuzzy weights of :func:`~torch_artseg.fitting.fuzzy.fuzzy_weights`;
   established joints are held by point-to-point constraints, bending costs a
   small stiffness energy;
3. each part is monitored with the three split criteria
   (:mod:`~torch_artseg.segmentation.criteria`); before a part that meets all three
   splits, criteria 1 and 3 are asked again of the part fitted without the bending
   stiffness (with global deformations only, as criterion 1 is defined): a body
   that bending explains there does not split;
4. a part that meets all three is replaced by two parts on either side of the
   kink, initialised from its bent centreline (its fixed and relocation zones);
5. the joint between the two new parts is located from their motions over the
   following frames (seed eq. 8, :func:`~torch_artseg.segmentation.joints.solve_joint`)
   in the rigid frames of the parts' end zones, declared *established* once the
   relative rotation determines it, then refined frame by frame by a Kalman filter.

The tracker works on contour points; reading frames and writing results is
done by :mod:`torch_artseg.pipeline`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import check_finite, check_floating, check_shape
from ..fitting.correspondence import closest_points
from ..fitting.fit import FitOptions, fit_model, init_from_moments
from ..fitting.fuzzy import fuzzy_weights
from ..geometry.deformations import _sinc_versinc, piecewise_bend
from ..geometry.rotations import matrix_to_angle, wrap_angle
from ..models.part import (GlobalDeformation, PartModel, PartParams, Pose, Shape, cat_params, contour_u_even,
                           part_primitive,
                           part_points)
from ..tracking.ekf import GaussianState, constant_velocity, ekf_predict, ekf_update
from ..tracking.gating import chi2_quantile
from .criteria import (CriteriaReport, SplitThresholds, evaluate_split, kink_profile, kink_threshold, is_misfit,
                       strongest_kink)
from .joints import JointEstimate, crossing_update, link_point_noise, solve_joint_robust

__all__ = ["TrackerOptions", "Part", "Joint", "SplitEvent", "FrameState", "ArticulatedTracker"]


def _check_int_option(options: object, name: str, low: int, *, optional: bool = False) -> None:
    """Raise ValueError unless option ``name`` of ``options`` is an int (not a bool) >= ``low``
    (or None, when ``optional``)."""
    v = getattr(options, name)
    if optional and v is None:
        return
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"{name}: expected {'None or ' if optional else ''}an integer >= {low}, got {v!r}")


def _finite_number(v: object) -> bool:
    """Whether ``v`` is a finite int or float (not a bool): the options' numeric checks."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class TrackerOptions:
    """Options of :class:`ArticulatedTracker` (relative to part size where it matters).

    thresholds: split criteria. min_age: frames a part is tracked before it may split;
    kink_both_sides: a kink must turn the contour on both sides of the part (default True);
    bend_check_iterations: before a part splits, it is fitted again from its parameters
    without the bending stiffness (below) and without the image border's points, up to
    this many Euler steps (default 60; None: no such fit); when criterion 1 fails on
    that fit's error and criterion 3 fails with that fit's bending angle (the kink's
    turning is under half of it), bending explains the data and the part does not split.
    The stiffness keeps a part from absorbing a joint, but it keeps a strongly bent
    elastic part under-bent as well: two held-out elastic rods cut by the image border
    at their base were fitted with bends of 37-39 degrees where their data bend by
    48-59, their errors of fit doubled and the contour's turning passed half the
    fitted bend, and they split. Neither criterion alone tells them from joints:
    fitted without the stiffness, a 3-link chain's first part bends over both joints,
    whose corners then turn the contour by just half that bend, and a finger's joint
    at 10-15 degrees is fitted about as well as its straight baseline; either part
    fails only one of the two. A part whose baseline error is beyond
    ``thresholds.misfit_error`` half-widths is not checked: it never fitted one body (a
    lone part over a 3-link chain bent from its first frame has a baseline of 0.16-0.30
    half-widths, where the rods had 0.05-0.09), so criterion 1 cannot tell there (on
    such chains the check held off splits that the chains needed). The fit runs only in
    the frames where a part would split.
    joint_clearance: no split at a kink within this many half-widths (along the axis) of
    one of the part's joints (None, the default: no such rule; 3.5 stopped a spurious split
    on one synthetic chain but also the real second split of short-linked fingers);
    kink_frames: a kink must have been seen in this many consecutive monitored frames,
    each time within 1.5 half-widths (along the axis) of where it is now (default 2: the
    previous frame too; 1: a single frame suffices; an integer >= 1); measure_free_ends: at a
    split, move each new part's free end to where its data end when it is more than a
    half-width off them (default True; False: the new part keeps the parent's end, which a
    parent over links of unequal width may place far beyond the data, so that the thin
    child reaches into its neighbour and splits again);
    baseline_frames: window of frames whose median rms, at its lowest so far, is the part's
    baseline error (:meth:`Part.baseline`).
    inherit_baseline: a part born of a split judges its error of fit (criterion 1) against
    the lower of its own baseline and its parent's at the split (default True; False: its
    own only; the 3D tracker does the same). A part born over two links whose joint bends
    from its first frame never fits one body: its own baseline, the error it settles to, is
    already that misfit, so criterion 1 could not hold (soft_shadow_jpeg_3_s40 of the second
    renderer under the ``mid`` occluder: a child over the base and middle links settled to
    0.27 half-widths against its parent's 0.17 and its sibling's 0.09, and never split while
    its data turned by 50 degrees for 12 frames). The parent's error is in pixels: what the
    contour's noise and the renderer leave, the same for a child's data. The misfit
    (:func:`~torch_artseg.segmentation.criteria.is_misfit`, which may stand for criterion 2
    and opens the whole part to the kink search) and the check that bending explains the
    data keep the part's own: they mark a fit that broke down from where the part had
    settled, and with the parent's they fired on young parts over a joint's corner
    (fast_3_s3_own: a part of 3 half-widths split into a stub 42 px wide). max_parts:
    upper bound on live parts. rounds / iterations: fuzzy-weight rounds per frame and
    Euler steps per round (at most: a fit whose every part has converged stops earlier).
    fit_rtol: the fit's convergence tolerance (the optimizer's ``rtol``, relative to the
    energy; default 1e-5). Looser takes fewer steps and is less accurate on fast motions:
    1e-3 took 3.1 instead of 4.5 steps a frame on arm_s0 (14.5 instead of 13.1 frames/s in
    one run each) but lost a part or a joint on 2 of the 56 runs of
    ``experiments/motions.py`` (seeds 0-1, both bending in 6-10 frames); 1e-4 (3.9 steps)
    lost a part on 2 of its 16 fast-bend runs (seeds 0-3, session 22).
    n_samples: model samples per part. fuzzifier: of the weights.
    overlap: how far (in half-widths) each new part extends past the kink.
    shape_frames / section_frames / section_guard: a part born of a split adapts its whole
    shape (half-width, half-length, squareness, tapering) during its first shape_frames
    frames (default 0) and its cross-section (half-width, squareness and tapering, the
    width's change along the axis) during its first section_frames frames (default 5);
    then its shape is held, and only its pose and bending follow the data. The length set
    at the split is kept. (Until session 12 the tapering was held at the split's, 0:
    links that narrow along their length, like a finger's, were fitted with their mean
    width, and their labels near the joints lost 1-4 % of the pixels.) The
    cross-section is fitted again because the split sets it from the parent, whose
    squareness fits the whole object, not each link (an ellipse, capped at
    ``max_squareness``, over a thin, a wide and a thin capsule link left the links'
    corners to a neighbour, which bent to take them in and carried the joint 7.3 px off;
    0.4 px with section_frames=5). A new part that spans a joint not yet found could take
    up that joint's growing bend in its cross-section instead of bending (on a chain whose
    second joint bends by 55 degrees over 9 frames just after the first split, it squared
    off, eps 0.1 and rms 0.7 -> 3.0 px, and never split): a part whose error of fit grows
    by more than section_guard times (default 1.5; None: no guard) from one frame to the
    next while its cross-section adapts holds it from then on, and that frame is fitted
    again. Measured against section_frames=0 (both with the two-sided width of the split,
    see ``_measure_width``): on the 37 synthetic development, held-out and box sequences
    joints within 2.5 px 43 -> 44 of 47 and the sum of their median errors 54.7 -> 47.2
    px; on the second renderer part counts 46 -> 47 of 48, joints within 2.5 px 48 -> 49;
    on the chains of strongly unequal link widths part counts 4 -> 6 of 6; under occlusion
    the arm's labels on its occluded frames 0.90 -> 0.84.
    max_squareness: upper bound on the parts' squareness ``eps`` (default 1.0: ends
    rounded or square, never pointed; a single part over a thin, a wide and a thin link
    otherwise fits a pointed shape whose ends overshoot the data, and its children inherit
    them; see :class:`~torch_artseg.models.part.PartModel`).
    joint_zone_margin: a part's bending zone keeps at least ``2 w + joint_zone_margin *
    w_n`` from each of its ends that is a joint, established or not (``w`` its
    half-width, ``w_n`` the neighbour's; default 1.5; None: only the model's own ``min(2
    w, L/2)``); a part whose margins leave no room for its zone (a short middle link)
    stays straight. Near a joint the silhouette is the union of both parts (a wide link's
    round end covers its narrow neighbour's end), and a part bending there fits its
    neighbour's outline and turns the end-zone frame that carries the joint: on the
    second renderer's 3-link chains of seed 43 a narrow middle link next to a wide one
    bent 10 degrees at its hidden end and carried the joint 5 px off. Over the 37
    synthetic development, held-out and box sequences the sum of the joints' median
    errors went from 38.5 to 32 px, on the second renderer's 48 from 121 to 84 px (2.0:
    28 and 77 px, but a wide-thin-wide chain's second joint was then not found: the thin
    middle link's margins reached past it).
    bending_stiffness: the bending energy ``0.5 k (L theta)^2`` per unit of data weight
    of the first part (``L`` its half-length, ``theta`` its bending angle; default 0.002);
    child_bending_stiffness: the same for the parts born of a split (default 0.008, 4
    times more: a link that bends next to its joint takes in its neighbour's outline there
    and carries the joint off with it: on the 37 synthetic development, held-out and box
    sequences the median joint error was 1.2 px with the first part's stiffness, 0.9 px
    with 4 times more). In a frame known to be occluded every part bends with
    bending_stiffness: a joint hidden behind the occluder can be neither seen nor split
    at, and bending is how a part that spans it follows it (with the stiffer children, an
    occluded 3-link chain's middle part came out of the occlusion beside its link).
    joint_min_rotation: relative rotation (radians) over the joint's frames needed to
    establish it; joint_max_residual: its residual bound in half-widths (of a part whose
    position is uncertain by joint_noise: the bound is on the residual whitened by each
    frame's noise, times joint_noise).
    joint_stiffness: constraint stiffness per unit of data weight. joint_noise: the
    uncertainty of a part's position in the joint's equations (eq. 8) and the Kalman
    filter's measurement noise, in half-widths; joint_axial_noise: the same along the axis
    of a part whose both ends are joints (a middle link: only the joints locate it there);
    joint_axis_prior: standard deviation (half-widths) of the prior that holds a joint near
    both parts' centrelines (None: no prior; it matters only where the motion leaves the
    joint poorly determined, e.g. little relative rotation). joint_crossing /
    joint_crossing_min_sin / joint_slide_noise: an established joint's coordinates along
    both parts' axes are also measured each frame where the axes cross
    (:func:`~torch_artseg.segmentation.joints.axes_crossing`), each axis uncertain by
    joint_crossing half-widths across itself (default 0.1; None: not measured), or by the
    two parts' larger error of fit in this frame where that is more (an axis is known no
    better than its part fits its data: a middle link lagging behind a fast swing fits to
    2-3 px, and its crossings, taken at 0.1 half-widths, held it there), in frames
    where the sine of the angle between the axes is at least joint_crossing_min_sin
    (default 0.25, about 14 degrees), after a random walk of joint_slide_noise half-widths
    (default 0.05) along the axes: a part's fitted frame slides along its axis as its
    neighbour hides and shows its end (a thin link's outline next to the joint lies inside
    a wide link's round end), which eq. (8) reads as the joint moving with it, and the
    crossing does not move with a slide (on the 24 chains of mixed link widths of
    ``experiments/sizes.py``, joints within 2.5 px 28 -> 34 of 36). restart_joint_history: when
    a part splits, its established joints are solved again from the frames after the split,
    held loosely (joint_resplit_noise half-widths, default 10: barely; 0.5 kept much of the
    parent's bias on 3-link chains) to their estimate; a joint not yet established
    keeps its earlier frames for how far it has turned, but only the frames after the split
    locate it (default True; False: keep every joint's history). The parent's zone frame
    that carried a joint need not have moved rigidly with the child (its bending zone may
    hold the next joint). joint_lost_fit: a part whose error of fit in a frame is beyond
    joint_lost_fit half-widths (default 0.5; None: every frame counts) counts for its
    joints as a coasting part there, in frames not known to be occluded: the frame
    neither locates a joint nor updates an established one. Such a fit has not found its
    link: a part born of a split while the next joint was bending too spans both links,
    and its frame follows neither (a 3-link chain whose two joints bend 50 degrees in 6
    frames: the first joint, located from those frames, was established 11 px off and
    went to 28 px). joint_settle_frames /
    joint_settle_scale: in the younger part's first joint_settle_frames frames (default 5)
    its pose is still settling after its split; the joint's noise there is
    joint_settle_scale times larger (default 3; 1: no difference).
    joint_still_frames / joint_still_rotation / joint_still_noise: a joint whose parts have
    stopped turning cannot be located from their motion (eq. 8 leaves it undetermined
    along the motion's null space), however long it is watched: when its last
    joint_still_frames frames that locate it (default 10; None: wait for the motion) span
    less than joint_still_rotation of relative rotation (default 3 degrees) and it has not
    turned joint_min_rotation, it is established from those frames with its split's kink
    as prior, joint_still_noise half-widths (default 0.5) loose (a chain that bent while
    hidden and then held still; a bend that stops soon after its split); but when it has
    turned joint_still_motion (default 6 degrees; None: never) it is located by its motion
    alone, as a joint that turned joint_min_rotation is: on bends of 22-32 degrees that
    stopped, eq. (8) over 6-18 degrees of turning placed joints within 1.5 px where the
    kink (a single frame's corner, up to a half-width off along the part next to a link
    of another width) left them 4-6.5 px off.
    gate_prob: chi-square gate of the data around each part's predicted contour (None:
    no gating); data outside every part's gate exert no force (an occluder's edges).
    gate_width: the gate's allowance, in half-widths, for the change of shape that the
    pose filter does not predict; gate_misfit: a lone part's gate also allows for its last
    rms error of fit, in frames not known to be occluded (default True; False: only
    gate_width and the pose's uncertainty. A lone part over a chain that bent into a Z
    while an occluder hid it fitted its data to 3-5 px, gated out its own contour down to
    25 % of it, followed what was left and left the image. Not with neighbours: a part's misfit is then often their data, and on an
    occluded 3-link chain the wider gate took more of them, the misfit grew and the part
    split in two; nor in occluded frames, where the gate keeps the occluder's edges out:
    there it moved an occluded chain's split by a frame and its joint by 1.7 px).
    pose_noise / motion_noise: the pose filter's measurement noise and process noise
    (acceleration), in half-widths (translations) and in half-widths per half-length
    (angles). coast_fraction: a part keeping less than this fraction of its usual data
    coasts on its prediction; pin_coasting: such a part stays joined to its neighbours
    that see their data (default True); swing_coasting: a coasting part joined to a part
    that sees its data keeps its shape but fits its pose to what it sees of itself, the
    joint holding its position (default True; False: it keeps its predicted pose. Under
    the occlusion experiment an arm's lower link, 29-50 % visible, stopped turning while
    its coasting part went on at the predicted rate). hold_unestablished: in a frame
    known to be occluded, a joint not yet established holds its two parts at the split's
    kink like an established one (default True; False: no constraint before the joint is
    established, and a part whose far end is hidden slides along its axis onto its
    neighbour). Both act only in frames known to be occluded or on coasting parts.
    joint_clear_support: in a frame known to be occluded, a joint whose two parts are both
    clear of the occluder counts as seen (its parts' poses enter its solution and may
    establish it, as in a clear frame): a part is clear when it does not coast, keeps at
    least this fraction of its usual data weight (:meth:`Part.usual_support`) and none
    of its data (weight >= 0.5) lie within two half-widths (of the thinnest part) of a
    gap in the contour, where the occluder's edges were cut out, or of the image border
    (default 0.9; None: every joint of an occluded frame is unseen, the rule before
    session 34). An occluder that passes over one end of a chain then leaves the joints
    at the other end to be found while it is there: chain3_s11 of ``occlusion.py
    --late``, whose second joint turned while the occluder was over its base, had it
    found (0.33 px) only with this; the clear runs measured never fired it (the frames
    a detector flags as occluded in a clear run keep their data).
    reacquire_fraction / reacquire_frames: when at
    least this fraction of the contour (default 0.1) lies farther than a half-width from
    every part's outline for this many frames in a row (default 2), the part with the
    least support relative to its usual one is turned about its joint onto those data
    (None: never; a part that slid onto its neighbour behind an occluder is otherwise not
    found again). Also in frames known to be occluded, whose contour should leave out the
    occluder's edges (the pipeline cuts them out). (Until session 12 the fraction was 0.2:
    an arm's lower link coming out from behind an occluder left 13-15 % of the contour
    unexplained for 5 frames before it reached 0.2; with 0.1 it is re-acquired 5 frames
    earlier, its labels on the occluded frames 0.87 -> 0.92. No clear synthetic sequence
    re-acquires either way; on the second renderer 3 of 48 do with 0.1.)
    misfit_after_occlusion: for this many frames after the last frame known to be
    occluded, the monitor treats a part's misfit as in an occluded frame: it neither
    stands for criterion 2 nor opens the whole part to the kink search (default 5; 0: from
    the first clear frame on, the rule before session 36). A part coming out from behind an
    occluder misfits until its fit has found its link again, and a kink anywhere along it
    is then no joint (held-out soft_shadow_jpeg_3_s44 under the second renderer's `late`
    occluder: a link misfitting at 3.0 px against 0.6, 3 frames after the occluder, split
    at a kink of its whole length into 4 parts; with 5, 3 parts).
    lost_fraction / lost_frames: a lone part (the object not yet split) is lost when, in
    a frame not known to be occluded, at least this fraction of the contour (default 0.5)
    lies farther than a half-width from its outline for this many frames in a row
    (default 3); it then starts again from the contour's moments, as in the first frame,
    and its pose filter restarts (its error history is kept: criterion 1 still compares
    its fit with the baseline of its first frames). None: never. A chain that bends into
    a Z behind an occluder leaves the one straight model it had over the Z's middle
    link, and the model's weak pull from data many half-widths away does not bring it
    back: the second renderer's colour_specular_3_s40 under its `mid` occluder drifted
    off the object after the occluder had gone (1 part of 3, rms 5 -> 43 px over the last
    20 frames). Re-acquisition (``reacquire_fraction``) needs a joint to turn about.
    off_object_frames: a part between two established joints whose axis (its middle
    80 %) lies mostly outside the object's outline for this many frames in a row, none
    known to be occluded, is put back between its neighbours' copies of those joints,
    straight, its shape kept and its pose filter restarted (default 3; None: never).
    Behind an occluder a middle link can settle a width beside its link, one side of its
    outline on the link's far edge, and fit that edge well: nothing else tells it is off
    the object (the second renderer's held-out soft_shadow_jpeg_3_s44 under its `late`
    occluder: its middle link beside the link for the last 12 frames, joints 4.9 and
    15.6 px off; 2.9 and 1.7 with the rule). A joint not yet established is no place to
    put it back (the motion family `bent`'s bent_3_s1_own, one of whose joints is never
    found, was put back 7 times between the wrong places without that condition).
    Outline points on the image border (``step(border=)``) do not count the axis out: a
    link may run out of the picture.
    """

    thresholds: SplitThresholds = SplitThresholds()
    min_age: int = 3
    kink_frames: int = 2
    kink_both_sides: bool = True
    bend_check_iterations: int | None = 60
    joint_clearance: float | None = None
    measure_free_ends: bool = True
    baseline_frames: int = 3
    inherit_baseline: bool = True
    max_parts: int = 6
    rounds: int = 1
    iterations: int = 5
    fit_rtol: float = 1e-5
    n_samples: int = 96
    fuzzifier: float = 2.0
    overlap: float = 0.5
    joint_min_rotation: float = math.radians(20.0)
    joint_max_residual: float = 0.25
    joint_stiffness: float = 0.01
    joint_noise: float = 0.1
    joint_axial_noise: float = 1.0
    joint_axis_prior: float | None = 0.15
    joint_crossing: float | None = 0.1
    joint_crossing_min_sin: float = 0.25
    joint_slide_noise: float = 0.05
    restart_joint_history: bool = True
    joint_resplit_noise: float = 10.0
    joint_lost_fit: float | None = 0.5
    joint_settle_frames: int = 5
    joint_settle_scale: float = 3.0
    joint_still_frames: int | None = 10
    joint_still_rotation: float = math.radians(3.0)
    joint_still_noise: float = 0.5
    joint_still_motion: float | None = math.radians(6.0)
    pin_coasting: bool = True
    hold_unestablished: bool = True
    joint_clear_support: float | None = 0.9
    swing_coasting: bool = True
    robust_scale: float = 1.0
    shape_frames: int = 0
    section_frames: int = 5
    section_guard: float | None = 1.5
    max_squareness: float = 1.0
    joint_zone_margin: float | None = 1.5
    bending_stiffness: float = 0.002
    child_bending_stiffness: float = 0.008
    gate_prob: float | None = 0.999
    pose_noise: float = 0.05
    motion_noise: float = 0.15
    coast_fraction: float = 0.35
    gate_width: float = 0.1
    gate_misfit: bool = True
    max_coast: int = 4
    velocity_damping: float = 0.7
    reacquire_fraction: float | None = 0.1
    reacquire_frames: int = 2
    misfit_after_occlusion: int = 5
    lost_fraction: float | None = 0.5
    lost_frames: int = 3
    off_object_frames: int | None = 3

    def __post_init__(self) -> None:
        v = self.lost_fraction
        if v is not None and not (_finite_number(v) and 0 < v <= 1):
            raise ValueError(f"lost_fraction: expected None or a number in (0, 1], got {v!r}")
        for name, low, optional in (("off_object_frames", 1, True), ("lost_frames", 1, False),
                                    ("misfit_after_occlusion", 0, False), ("kink_frames", 1, False),
                                    ("bend_check_iterations", 1, True), ("shape_frames", 0, False),
                                    ("section_frames", 0, False), ("joint_still_frames", 3, True)):
            _check_int_option(self, name, low, optional=optional)
        g = self.section_guard
        if g is not None and not (isinstance(g, (int, float)) and not isinstance(g, bool) and g > 1):
            raise ValueError(f"section_guard: expected None or a number > 1, got {g!r}")
        for name in ("bending_stiffness", "child_bending_stiffness", "fit_rtol"):
            v = getattr(self, name)
            if not (_finite_number(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
        for name in ("joint_zone_margin", "joint_still_motion"):
            v = getattr(self, name)
            if v is not None and not (_finite_number(v) and v >= 0):
                raise ValueError(f"{name}: expected None or a finite number >= 0, got {v!r}")
        v = self.joint_lost_fit
        if v is not None and not (_finite_number(v) and v > 0):
            raise ValueError(f"joint_lost_fit: expected None or a finite number > 0, got {v!r}")
        v = self.joint_clear_support
        if v is not None and not (_finite_number(v) and 0 < v <= 1):
            raise ValueError(f"joint_clear_support: expected None or a number in (0, 1], got {v!r}")
        for name in ("joint_still_rotation", "joint_still_noise"):
            v = getattr(self, name)
            if not (_finite_number(v) and v > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")


@dataclass
class Part:
    """A live part: its id, lineage, parameters (one item) and monitoring history."""

    id: int
    parent: int | None
    created_frame: int
    params: PartParams
    prev: PartParams | None = None
    rms_history: list = field(default_factory=list)
    theta_history: list = field(default_factory=list)
    report: CriteriaReport | None = None
    # the kink profiles of the last monitored frames, oldest first: (strengths (N,), model y
    # (N,), that frame's report), as many as ``kink_frames`` persistence looks back at
    kinks: list = field(default_factory=list)
    pose_filter: GaussianState | None = None  # over [x, y, angle, vx, vy, vangle]
    support: list = field(default_factory=list)  # data weight each frame
    coasting: bool = False
    coast_frames: int = 0
    section_held: bool = False  # its cross-section no longer adapts (see TrackerOptions.section_guard)
    off_object: int = 0  # consecutive clear frames with its axis mostly outside the outline
    # its parent's baseline at the split (TrackerOptions.inherit_baseline); None: its own only
    inherited_baseline: float | None = None

    @property
    def age(self) -> int:
        return len(self.rms_history)

    def usual_support(self) -> float | None:
        """The part's usual data weight: the median over its last 10 frames that did not
        coast (None before 3 such frames)."""
        return float(torch.tensor(self.support[-10:]).median()) if len(self.support) >= 3 else None

    def baseline(self, n: int, *, own: bool = False) -> float:
        """The part's baseline error of fit: the lowest median rms over ``n`` consecutive
        earlier frames (the current frame excluded). A straight part's first frames give
        it; a new part, whose first frames after a split fit worse while it settles,
        gets the error it reaches once settled, or ``inherited_baseline`` (its parent's)
        where that is lower (``own=True``: its own only). 0 before its first frame."""
        h = self.rms_history[:-1] if len(self.rms_history) > n else self.rms_history
        if not h:
            return 0.0
        if len(h) <= n:
            mine = float(torch.tensor(h).median())
        else:
            mine = float(torch.tensor(h).unfold(0, n, 1).median(-1).values.min())
        return mine if own or self.inherited_baseline is None else min(mine, self.inherited_baseline)


@dataclass
class Joint:
    """A joint between parts ``a`` and ``b``: ``p_a``, ``p_b`` in each part's model frame."""

    id: int
    a: int
    b: int
    created_frame: int
    p_a: Tensor
    p_b: Tensor
    established_frame: int | None = None
    state: GaussianState | None = None
    frames: list = field(default_factory=list)  # (R_a, c_a, R_b, c_b) per frame since creation
    seen: list = field(default_factory=list)  # per frame: neither part was coasting
    ages: list = field(default_factory=list)  # per frame: the younger part's age (frames)
    stale: int = 0  # leading frames recorded before a part split: rotation, not position
    residual: float = float("nan")
    reestimate: bool = False  # solve again from the frames since a part split
    before_split: Tensor | None = None  # [p_a; p_b] when it was last set
    side_a: int = 1  # which end zone of part a holds the joint (+1 relocation, -1 fixed)
    side_b: int = -1

    @property
    def established(self) -> bool:
        return self.established_frame is not None

    def other(self, pid: int) -> int:
        """The id of the joint's part that is not ``pid`` (one of its two parts)."""
        return self.b if pid == self.a else self.a

    def side_of(self, pid: int) -> int:
        """Which end zone of part ``pid`` holds the joint (+1 relocation, -1 fixed)."""
        return self.side_a if pid == self.a else self.side_b

    def point_in(self, pid: int) -> Tensor:
        """``(d,)`` the joint in part ``pid``'s end-zone frame."""
        return self.p_a if pid == self.a else self.p_b


class SplitEvent(NamedTuple):
    """A split: at ``frame`` part ``part`` was replaced by ``into = (a, b)``."""

    frame: int
    part: int
    into: tuple[int, int]


class FrameState(NamedTuple):
    """What the tracker knows after a frame.

    parts: live parts (id order); params: :class:`PartParams` of the live parts stacked
    (B = number of parts); joints: established joints as ``(joint, x)`` with ``x (d,)``
    world position; weights: ``(B, N)`` force weights of the data; rms: ``(B,)``;
    split: the :class:`SplitEvent` of this frame or None.
    """

    frame: int
    parts: list
    params: PartParams
    joints: list
    weights: Tensor
    rms: Tensor
    split: SplitEvent | None


@functools.lru_cache(maxsize=8)
def _chi2_1(prob: float) -> float:
    """Chi-square quantile with one degree of freedom (cached: the same every frame)."""
    return float(chi2_quantile(prob, 1, dtype=torch.float64))


def _with_kink_rms(rms: float, sq_dist: Tensor, near: Tensor) -> float:
    """Criterion 1's error of fit: ``rms``, or the rms of the data ``near`` the kink
    (``(N,)`` bool; their squared distances among ``sq_dist (N,)``) when larger and they
    are at least 4: on a long part a kink raises the residuals of a few data, hardly the
    whole part's rms."""
    if int(near.sum()) >= 4:
        return max(rms, float(sq_dist[near].mean().sqrt()))
    return rms


def _extrapolate(cur: PartParams, prev: PartParams | None, damping: float) -> PartParams:
    """Damped constant-velocity prediction of the pose (shape and bending are kept)."""
    if prev is None:
        return cur
    dc = cur.pose.translation - prev.pose.translation
    da = wrap_angle(cur.pose.rotation - prev.pose.rotation)
    return cur._replace(pose=Pose(cur.pose.translation + damping * dc, cur.pose.rotation + damping * da))


def _pose_residual(z: Tensor, hx: Tensor) -> Tensor:
    """Pose innovation with the angle wrapped to ``[-pi, pi)``."""
    r = z - hx
    return torch.cat([r[..., :2], wrap_angle(r[..., 2:])], -1)


def _frame_of(params: PartParams, side: int = 0) -> tuple[Tensor, Tensor]:
    """World frame ``(R (B, 2, 2), c (B, 2))`` of a part, or of one of its end zones.

    ``side = 0``: the model frame. ``side = -1`` / ``+1``: the rigid frame of the fixed
    (``y <= b1``) / relocation (``y >= b2``) zone, which moves rigidly whatever the
    bending: a joint at that end of the part is tracked in that frame. From eq. (2),
    the zone maps ``p -> M (p - (0, b)) + t`` with ``M = [[cos th, sin th], [-sin th, cos th]]``,
    ``th = b0 (b - y0)``, ``t = ((1 - cos th)/b0, y0 + sin th / b0)``.
    """
    if side == 0:
        return params.rotation_matrix(), params.pose.translation
    return _frames_of(params, (side,))[side]


def _frames_of(params: PartParams, sides) -> dict[int, tuple[Tensor, Tensor]]:
    """:func:`_frame_of` for several end zones ``sides`` (each -1 or +1) of the same
    parts, computed together: ``{side: (R (B, 2, 2), c (B, 2))}``."""
    sides = tuple(sides)
    R, c = params.rotation_matrix(), params.pose.translation
    g = params.deformation
    b = torch.stack([g.b1 if side < 0 else g.b2 for side in sides])  # (S, B)
    y0 = 0.5 * (g.b1 + g.b2)
    sarm = b - y0
    th = g.b0 * sarm
    co, si = torch.cos(th), torch.sin(th)
    M = torch.stack([torch.stack([co, si], -1), torch.stack([-si, co], -1)], -2)  # (S, B, 2, 2)
    sc, vs = _sinc_versinc(th)
    t = torch.stack([sarm * vs, y0 + sarm * sc], -1)
    off = t - M[..., :, 1] * b.unsqueeze(-1)
    Re = R @ M
    ce = c + (R @ off.unsqueeze(-1)).squeeze(-1)
    return {side: (Re[k], ce[k]) for k, side in enumerate(sides)}


def _centreline(params: PartParams, ys: Tensor) -> Tensor:
    """``(B, n, 2)`` world points of the parts' bent centrelines at model ``y = ys (B, n)``."""
    axis = torch.stack([torch.zeros_like(ys), ys], -1)
    g = params.deformation
    bent = piecewise_bend(axis, g.b0, g.b1, g.b2)
    R, c = _frame_of(params)
    return c.unsqueeze(1) + (bent.unsqueeze(-2) * R.unsqueeze(-3)).sum(-1)


def _inside_polygon(q: Tensor, poly: Tensor) -> Tensor:
    """``(M,)`` bool: whether each point of ``q (M, 2)`` lies inside the closed polygon
    ``poly (N, 2)`` (even-odd rule: the number of its edges that a ray in +x crosses)."""
    a, b = poly, torch.roll(poly, -1, 0)
    x, y = q[:, 0:1], q[:, 1:2]
    spans = (a[:, 1] > y) != (b[:, 1] > y)  # (M, N)
    dy = b[:, 1] - a[:, 1]
    xc = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / torch.where(dy == 0, torch.ones_like(dy), dy)
    return ((spans & (x < xc)).sum(-1) % 2) == 1


def _relative_turn(R0: Tensor, R1: Tensor) -> Tensor:
    """``(T,)`` the relative rotation ``R0^T R1`` (``(T, 2, 2)`` each) of each frame minus
    the first frame's, wrapped to ``(-pi, pi]`` (radians)."""
    rel = matrix_to_angle(R0.transpose(-1, -2) @ R1)
    return wrap_angle(rel - rel[0])


def _rotation_spread(R0: Tensor, R1: Tensor, mask: Tensor | None = None) -> float:
    """Range (radians) of the relative rotation ``R0^T R1`` (``(T, 2, 2)`` each) over the
    frames in ``mask (T,) bool`` (default all): its largest minus its smallest value, so
    that a joint that bends and then straightens again past where it was first seen
    counts both ways (for a monotonic bend, its change from the first frame)."""
    if mask is not None:
        R0, R1 = R0[mask], R1[mask]
    rel = _relative_turn(R0, R1)
    return float(rel.max() - rel.min())


def reattach_joint_end(j, side: str, child_id: int, xw: Tensor, parent: PartParams, child: PartParams,
                       frame_of) -> None:
    """Move end ``side`` (``"a"`` or ``"b"``) of joint ``j`` from a part that split to the
    child ``child_id`` (params ``child``) that holds its world point ``xw (d,)``.

    The joint goes to the child's end zone on its side of the child's centre, ``p_a`` /
    ``p_b`` is re-expressed there, a filter state keeps its covariance, and the joint's
    recorded frames (``j.frames``, tuples ``(R_a, c_a, R_b, c_b)``) are re-expressed in the
    child's zone, which moved rigidly with the parent's zone that carried the joint.
    ``frame_of(params, side=0) -> (R (1, d, d), c (1, d))`` is the tracker's zone frame
    (2D: ``_frame_of``; 3D: ``tracker3d.zone_frame``). Shared by both trackers."""
    old_side = j.side_a if side == "a" else j.side_b
    Rp, cpz = frame_of(parent, old_side)  # the parent's zone frame that carried it
    Rc, cc = frame_of(child)
    new_side = 1 if float((Rc[0].T @ (xw - cc[0]))[1]) > 0 else -1
    Rz, cz = frame_of(child, new_side)
    local = Rz[0].T @ (xw - cz[0])
    setattr(j, side, child_id)
    if side == "a":
        j.p_a, j.side_a = local, new_side
    else:
        j.p_b, j.side_b = local, new_side
    if j.state is not None:
        j.state = GaussianState(torch.cat([j.p_a, j.p_b]), j.state.P)
    R_rel = Rp[0].T @ Rz[0]
    t_rel = Rp[0].T @ (cz[0] - cpz[0])
    k = 0 if side == "a" else 2
    for n, f in enumerate(j.frames):
        f = list(f)
        f[k + 1] = f[k + 1] + f[k] @ t_rel
        f[k] = f[k] @ R_rel
        j.frames[n] = tuple(f)


class ArticulatedTracker:
    """Active part decomposition of a planar articulated object from contour points.

    Args:
        options: :class:`TrackerOptions`.
        dtype, device: of the computation (default float64 on CPU).

    Call :meth:`step` once per frame with that frame's contour; read
    :attr:`parts`, :attr:`joints`, :attr:`splits`.
    """

    def __init__(self, *, options: TrackerOptions = TrackerOptions(), dtype: torch.dtype = torch.float64,
                 device=None) -> None:
        self.options = options
        self.dtype, self.device = dtype, device
        self.parts: list[Part] = []
        self.joints: list[Joint] = []
        self.splits: list[SplitEvent] = []
        self._next_part = 1
        self._next_joint = 1
        self._unexplained = 0  # consecutive frames with contour that no part explains
        self._since_occluded: int | None = None  # frames since the last one known to be occluded
        self._lost = 0  # consecutive clear frames in which a lone part left most of the contour
        self.restarts = 0  # times a lost lone part started again (TrackerOptions.lost_fraction)
        self.replaced = 0  # times a middle part off the object was put back (off_object_frames)
        self._border: Tensor | None = None  # this step's data on the image border (see step)
        self.frame = -1

    # ------------------------------------------------------------------ fitting
    def _prior_energy(self, ids: list[int], n_data: Tensor, *, occluded: bool = False):
        """Energies added to the data forces: a bending stiffness (global deformations
        cost energy, seed's framework) and the point-to-point joint constraints.
        ``occluded``: the frame is known to be occluded (every part bends with
        ``bending_stiffness``)."""
        o = self.options
        est = [j for j in self.joints if self._joins(j, occluded)]
        k = o.joint_stiffness * n_data
        child = o.bending_stiffness if occluded else o.child_bending_stiffness
        kb = n_data * torch.tensor([o.bending_stiffness if self.part(pid).parent is None else child
                                    for pid in ids], dtype=n_data.dtype, device=n_data.device)
        index = {pid: i for i, pid in enumerate(ids)}

        pairs = []
        for j in est:
            ia, ib = index[j.a], index[j.b]
            sel = torch.zeros(len(ids), dtype=n_data.dtype, device=n_data.device)
            sel[ia] += 1.0
            sel[ib] += 1.0
            pairs.append((j, ia, ib, sel, torch.minimum(k[ia], k[ib])))
        sides = sorted({side for j in est for side in (j.side_a, j.side_b)})

        def energy(model: PartModel) -> Tensor:
            hl = (model.a0 * model.a2).detach()
            theta = model.b0 * (model.b2 - model.b1)
            e = 0.5 * kb * (hl * theta).square()
            if not pairs:
                return e
            # the parts' end-zone frames, per side, computed once
            frames = _frames_of(model.params, sides)
            for j, ia, ib, sel, kj in pairs:
                Ra, ca = frames[j.side_a]
                Rb, cb = frames[j.side_b]
                xa = ca[ia] + Ra[ia] @ j.p_a
                xb = cb[ib] + Rb[ib] @ j.p_b
                gap = 0.5 * (xa - xb).square().sum() * kj
                e = e + gap * sel
            return e

        return energy

    def _fit(self, points: Tensor, init: PartParams, ids: list[int],
             accept: Tensor | None = None, *, occluded: bool = False,
             u_s: Tensor | None = None) -> tuple[PartModel, Tensor, Tensor]:
        """Fit the parts ``ids`` (starting from ``init``) to the frame's contour; ``u_s``:
        their outline samples' model coordinates on ``init`` when already known."""
        o = self.options
        K = init.pose.translation.shape[0]
        N = points.shape[0]
        data = points.unsqueeze(0).expand(K, N, 2)
        model = PartModel.from_params(init, n_nodes=None, max_squareness=o.max_squareness)
        model.set_zone_margin(self._zone_margins(ids, init))
        if u_s is None:
            u_s = contour_u_even(init.shape, o.n_samples)
        fopts = self._fit_options(o.iterations)
        # a new part's shape may adapt during its first frames, then is held (rigid parts): its
        # cross-section (half-width, squareness, tapering) for section_frames, the rest
        # (its length) for shape_frames
        parts = [self.part(pid) for pid in ids]
        whole = torch.tensor([p.parent is not None and p.age >= o.shape_frames for p in parts], device=points.device)
        section = torch.tensor([p.parent is not None and not self._section_adapts(p) for p in parts],
                               device=points.device)
        fixed = ({"a1": section, "a2": whole, "eps": section, "taper": section}
                 if bool(whole.any() or section.any()) else None)
        for r in range(o.rounds if K > 1 else 1):
            with torch.no_grad():
                weights = self._data_weights(points, model, ids, u_s, accept, whole)
                if r == 0:
                    coast = self._coasting(ids, weights)
                    if bool(coast.any()):
                        # a coasting part joined to a neighbour that sees its data still
                        # turns with what it sees of itself: the joint holds its position
                        swing = coast & self._swinging(ids, occluded, coast.device)
                        held = {n: (coast & ~swing if n in ("translation", "rotation") else coast)
                                | (fixed[n] if fixed and n in fixed else torch.zeros_like(coast))
                                for n in ("translation", "rotation", "a1", "a2", "eps", "taper", "b0", "b1", "b2")}
                        fixed = held
            extra = self._prior_energy(ids, weights.sum(-1), occluded=occluded)
            fit_model(model, data, weights=weights, options=fopts, extra_energy=extra, fixed=fixed,
                      samples_u=u_s)
        with torch.no_grad():
            samples = model(u_s)
            corr = closest_points(data, samples, search="vertex")
            weights = self._data_weights(points, model, ids, u_s, accept, whole)
            rms = torch.sqrt((weights * corr.sq_dist).sum(-1) / weights.sum(-1).clamp_min(1e-12))
        if o.section_guard is not None and self._guard_sections(ids, rms):
            return self._fit(points, init, ids, accept, occluded=occluded, u_s=u_s)
        return model, weights, rms

    def _fit_options(self, max_iter: int) -> FitOptions:
        """The options of the tracker's fits, with at most ``max_iter`` Euler steps."""
        o = self.options
        return FitOptions(n_samples=o.n_samples, max_iter=max_iter, rtol=o.fit_rtol, robust="cauchy",
                          robust_scale=o.robust_scale)

    def _data_weights(self, points: Tensor, model: PartModel, ids: list[int], u_s: Tensor,
                      accept: Tensor | None, held: Tensor) -> Tensor:
        """Force weights ``(K, N)`` of the data on the parts ``ids`` (``model``): the
        assignment (:meth:`_assign`; all data for a lone part), times the gate ``accept``
        ``(K, N)`` if any, without the image border's data on the parts whose length is
        held ``(K,)`` (:meth:`_off_border`)."""
        K = len(ids)
        if K > 1:
            weights = self._assign(points, model, ids, u_s)
        else:
            weights = torch.ones(K, points.shape[0], dtype=points.dtype, device=points.device)
        if accept is not None:
            weights = weights * accept.to(weights.dtype)
        return self._off_border(weights, held)

    def _off_border(self, weights: Tensor, held: Tensor) -> Tensor:
        """``weights (K, N)`` with the data on the image border (this step's ``border``)
        exerting no force on the parts whose length is held ``(K,)``: their outline is
        known, and where the picture ends is not their end."""
        b = self._border
        if b is None or not bool(held.any()):
            return weights
        return weights.masked_fill(held.unsqueeze(-1) & b.unsqueeze(0), 0.0)

    def _zone_margins(self, ids: list[int], params: PartParams) -> Tensor | None:
        """``(K, 2)`` least distances of the bending zones of parts ``ids`` (with parameters
        ``params``) from their ``-y`` and ``+y`` ends: ``2 w + joint_zone_margin * w_n``
        at an end that is a joint (``w``, ``w_n`` the half-widths of the part and of its
        neighbour there), 0 elsewhere; None without joints or margin."""
        k = self.options.joint_zone_margin
        if k is None or not self.joints:
            return None
        t = params.pose.translation
        w = params.half_width().detach()
        margin = torch.zeros(len(ids), 2, dtype=t.dtype, device=t.device)
        index = {pid: i for i, pid in enumerate(ids)}
        for j in self.joints:
            for pid, other in ((j.a, j.b), (j.b, j.a)):
                i = index.get(pid)
                if i is None:
                    continue
                i_other = index.get(other)
                w_n = w[i_other] if i_other is not None else self.part(other).params.half_width()[0].detach()
                end = 0 if j.side_of(pid) < 0 else 1
                margin[i, end] = torch.maximum(margin[i, end], 2.0 * w[i] + k * w_n)
        return margin

    def _guard_sections(self, ids: list[int], rms: Tensor) -> bool:
        """Hold for good the cross-section of each part still adapting it whose error of
        fit ``rms (K,)`` grew by more than ``section_guard`` times since its last frame;
        True if any was (the frame is then fitted again)."""
        held = False
        for k, pid in enumerate(ids):
            p = self.part(pid)
            if (self._section_adapts(p) and p.rms_history
                    and float(rms[k]) > self.options.section_guard * p.rms_history[-1]):
                p.section_held = held = True
        return held

    def _section_adapts(self, p: Part) -> bool:
        """Whether part ``p``'s cross-section (half-width, squareness, tapering) follows the data in
        this frame: a part born of a split, in its first ``max(shape_frames,
        section_frames)`` frames, unless the guard has held it."""
        o = self.options
        return p.parent is not None and not p.section_held and p.age < max(o.shape_frames, o.section_frames)

    def _pin_coasting(self) -> None:
        """A coasting part keeps its predicted rotation but stays joined: it is moved so that
        its copies of its joints (established, or still the split's kink: the best guess
        there is) meet those of the neighbours that see their data (the mean gap, for a
        part between two). Without this, a part hidden for long drifts on its prediction."""
        if not self.options.pin_coasting:
            return
        for part in self.parts:
            if not part.coasting:
                continue
            gaps = [self._joint_point(j, other) - self._joint_point(j, part.id)
                    for j, other in self._seen_joints(part.id)]
            if gaps:
                shift = torch.stack(gaps).mean(0)
                p = part.params
                part.params = p._replace(pose=p.pose._replace(translation=p.pose.translation + shift))

    def _joins(self, j: Joint, occluded: bool) -> bool:
        """Whether joint ``j`` holds its parts together in this frame's fit: once
        established; before that, in a frame known to be occluded (``hold_unestablished``),
        at the split's kink: its parts' poses are then no evidence for the joint, and a part
        whose far end is hidden otherwise slides along its axis onto its neighbour."""
        return j.established or (occluded and self.options.hold_unestablished)

    def _swinging(self, ids: list[int], occluded: bool, device) -> Tensor:
        """``(K,)`` bool: parts held by a joint (in the fit's energy, :meth:`_joins`) to a
        part that is not coasting."""
        flags = [self.options.swing_coasting and any(self._joins(j, occluded) for j, _ in self._seen_joints(pid))
                 for pid in ids]
        return torch.tensor(flags, dtype=torch.bool, device=device)

    def _seen_joints(self, pid: int) -> list:
        """``(joint, other part id)`` for the joints of part ``pid`` whose other part is not
        coasting (sees its data)."""
        out = []
        for j in self.joints:
            if pid in (j.a, j.b):
                other = j.other(pid)
                if not self.part(other).coasting:
                    out.append((j, other))
        return out

    def _coasting(self, ids: list[int], weights: Tensor) -> Tensor:
        """``(K,)`` bool: parts whose data support fell below ``coast_fraction`` of their
        usual support (contour hidden by an occluder): they keep their prediction."""
        o = self.options
        out = torch.zeros(len(ids), dtype=torch.bool, device=weights.device)
        for i, pid in enumerate(ids):
            part = self.part(pid)
            sup = float(weights[i].sum())
            usual = part.usual_support()
            part.coasting = usual is not None and sup < o.coast_fraction * usual
            part.coast_frames = part.coast_frames + 1 if part.coasting else 0
            out[i] = part.coasting
            if not part.coasting:
                part.support.append(sup)
        return out

    def _assign(self, points: Tensor, model: PartModel, ids: list[int], u_s: Tensor) -> Tensor:
        """Force weights ``(K, N)``: each datum belongs to the part whose axis it is
        nearest (as the seed's fixed / relocation zone data), except the *orphan* data
        around a joint, which are shared by the joint's two parts with fuzzy weights."""
        o = self.options
        p = model.params.detach()
        R, c = _frame_of(p)
        hw = p.half_width()
        hl = p.half_length()
        q = ((points.unsqueeze(0) - c.unsqueeze(1)).unsqueeze(-2) * R.transpose(-1, -2).unsqueeze(1)).sum(-1)
        reach = (hl - hw).clamp_min(0.0).unsqueeze(-1)
        yc = torch.maximum(torch.minimum(q[..., 1], reach), -reach)
        sd = torch.sqrt(q[..., 0].square() + (q[..., 1] - yc).square()) - hw.unsqueeze(-1)  # (K, N)
        K = sd.shape[0]
        weights = torch.nn.functional.one_hot(sd.argmin(0), K).T.to(points.dtype)
        index = {pid: i for i, pid in enumerate(ids)}
        corr = None
        joints = [j for j in self.joints if j.a in index and j.b in index]
        frames = _frames_of(p, sorted({side for j in joints for side in (j.side_a, j.side_b)})) if joints else {}
        for j in joints:
            ia, ib = index[j.a], index[j.b]
            Ra, ca = frames[j.side_a]
            Rb, cb = frames[j.side_b]
            xj = 0.5 * (ca[ia] + Ra[ia] @ j.p_a + cb[ib] + Rb[ib] @ j.p_b)
            r = (1.0 + o.overlap) * float(torch.minimum(hw[ia], hw[ib]))
            orphan = (points - xj).norm(dim=-1) < r
            if not bool(orphan.any()):
                continue
            if corr is None:
                corr = closest_points(points.unsqueeze(0).expand(K, -1, -1), model(u_s), search="vertex")
            pair = torch.stack([corr.sq_dist[ia], corr.sq_dist[ib]], -1)[orphan]
            fw = fuzzy_weights(pair, fuzzifier=o.fuzzifier)
            weights[:, orphan] = 0.0
            weights[ia, orphan] = fw[:, 0]
            weights[ib, orphan] = fw[:, 1]
        return weights

    # ------------------------------------------------------------------ public
    def step(self, points: Tensor, *, allow_split: bool = True, occluded: bool | None = None,
             border: Tensor | None = None) -> FrameState:
        """Process the next frame's contour.

        Args:
            points: ``(N, 2)`` ordered closed contour of the object (pixels), N >= 16. It may
                have gaps (consecutive points more than 4 median spacings apart: contour
                hidden by an occluder and left out); the data next to a gap are not taken
                for kinks.
            allow_split: False: no part is split in this frame (e.g. a contour cut by an
                occluder whose corners are not the object's kinks).
            occluded: the caller knows an occluder hides part of the object in this frame:
                its part poses neither establish a joint nor enter a joint's solution, and
                the parts born of a split bend as easily as the first part
                (``TrackerOptions.child_bending_stiffness``). Default: ``not allow_split``.
            border: optional ``(N,)`` bool, True for the points where the outline follows
                the image border (the object runs out of the picture there,
                :func:`~torch_artseg.io.points_inside_image`): they exert no force on
                the parts whose length is held (their outline is known; where the picture
                ends is not their end). A part still adapting its length fits them (a
                link cut by the border from the start is modelled as far as it is seen).
                The outline's turning next to them, the picture's corners, is not taken
                for a kink (as next to a gap).

        Returns:
            :class:`FrameState`.
        """
        check_shape(points, ("N", 2), "points")
        check_floating(points, "points")
        check_finite(points, "points")
        if points.shape[0] < 16:
            raise ValueError(f"points: expected at least 16 contour points, got {points.shape[0]}")
        points = points.to(dtype=self.dtype, device=self.device)
        if border is not None:
            check_shape(border, (points.shape[0],), "border")
            if border.dtype != torch.bool:
                raise TypeError(f"border: expected a bool tensor, got {border.dtype}")
            border = border.to(device=self.device)
            if not bool(border.any()):
                border = None
        self._border = border
        self.frame += 1
        t = self.frame
        if not self.parts:
            p0 = init_from_moments(points.unsqueeze(0))
            self.parts.append(Part(self._next_part, None, t, p0))
            self._next_part += 1
        if occluded is None:
            occluded = not allow_split
        init, cov = self._predict()
        ids = [p.id for p in self.parts]
        u_s = contour_u_even(init.shape, self.options.n_samples)  # shared by the gate and the fit
        accept = self._gate(points, init, cov, u_s, occluded=bool(occluded))
        model, weights, rms = self._fit(points, init, ids, accept=accept, occluded=bool(occluded), u_s=u_s)
        self._store(model, rms)
        self._pin_coasting()
        self._filter(init)
        # the data's nearest points on every part's outline: read by re-acquisition and the monitor
        match = self._outline_match(points, model) if allow_split or not occluded else None
        # re-acquisition runs in occluded frames too: what the occluder leaves of a link is
        # often all there is to turn its part back onto before the occluder has passed
        moved = match is not None and (self._reacquire(points, weights, match)
                                       or self._restart_lost(points, match, occluded=bool(occluded))
                                       or self._replace_off_object(points, occluded=bool(occluded)))
        self._since_occluded = 0 if occluded else (None if self._since_occluded is None else self._since_occluded + 1)
        # just after an occluder has gone, a part's misfit is still the occlusion's
        recent = self._since_occluded is not None and self._since_occluded <= self.options.misfit_after_occlusion
        split = self._monitor(points, model, weights, t, match, occluded=bool(occluded) or recent) \
            if allow_split and not moved else None
        if split is not None or moved:
            init = cat_params([p.params for p in self.parts])
            ids = [p.id for p in self.parts]
            model, weights, rms = self._fit(points, init, ids, occluded=bool(occluded))
            self._store(model, rms, record=False)
        clear = self._clear_of_occluder(points, weights) if occluded else set()
        self._update_joints(t, occluded=bool(occluded), clear=clear)
        params = cat_params([p.params for p in self.parts])
        joints = [(j, self.joint_position(j)) for j in self.joints if j.established]
        return FrameState(t, list(self.parts), params, joints, weights, rms, split)

    def _clear_of_occluder(self, points: Tensor, weights: Tensor) -> set[int]:
        """The ids of the parts clear of this occluded frame's occluder
        (``TrackerOptions.joint_clear_support``; none with it None). ``points (N, 2)``,
        ``weights (K, N)``: the frame's contour and the parts' final force weights."""
        lim = self.options.joint_clear_support
        if lim is None or not self.parts:
            return set()
        gap = self._near_gap(points, self._border)
        near = None
        if gap is not None:
            near = gap(2.0 * min(float(p.params.half_width()[0]) for p in self.parts))
        clear = set()
        for i, p in enumerate(self.parts):
            usual = p.usual_support()
            if p.coasting or usual is None or float(weights[i].sum()) < lim * usual:
                continue
            if near is not None and bool(((weights[i] >= 0.5) & near).any()):
                continue
            clear.add(p.id)
        return clear

    def _outline_match(self, points: Tensor, model: PartModel):
        """Each part's outline samples (even in arc length) and the nearest point on each
        part's outline of every datum (:func:`closest_points` over ``(K, N)``)."""
        with torch.no_grad():
            sm = model.sample(self.options.n_samples, with_normals=False, even=True)
            corr = closest_points(points.unsqueeze(0).expand(len(self.parts), -1, -1), sm.points, search="vertex")
        return sm, corr

    def _far_from_outlines(self, match) -> tuple[Tensor, Tensor]:
        """``(N,)`` bool: the data farther than a half-width from every part's outline (of
        :meth:`_outline_match`), and the parts' half-widths ``(K,)``."""
        d = match[1].sq_dist.sqrt()
        hw = torch.stack([p.params.half_width()[0] for p in self.parts])
        return (d > hw.unsqueeze(-1)).all(0), hw

    def _reacquire(self, points: Tensor, weights: Tensor, match) -> bool:
        """Give a lost part back the contour that no part explains.

        A part whose data slid away (e.g. onto its neighbour while an occluder hid it) is
        not found again by its own fit. When, for ``reacquire_frames`` frames in a row, at
        least ``reacquire_fraction`` of the contour lies farther than a half-width from
        every part's outline, the part with the least support relative to its usual one is
        turned about its joint with a part that sees its data so that its axis points at
        those data (its shape is kept, its pose filter restarts). Returns whether a part
        was moved (the frame is then fitted again)."""
        o = self.options
        if o.reacquire_fraction is None or len(self.parts) < 2:
            return False
        K = len(self.parts)
        far, hw = self._far_from_outlines(match)
        self._unexplained = self._unexplained + 1 if float(far.to(hw.dtype).mean()) >= o.reacquire_fraction else 0
        if self._unexplained < o.reacquire_frames:
            return False
        ratios = []
        for i, part in enumerate(self.parts):
            usual = part.usual_support()
            ratios.append(float(weights[i].sum()) / usual if usual else math.inf)
        i = min(range(K), key=lambda k: ratios[k])
        lost = self.parts[i]
        seen = self._seen_joints(lost.id)
        if not seen:
            return False
        j, other = seen[0]  # the part is turned about its first joint with a part that sees its data
        xj = self._joint_point(j, other)
        pj = j.point_in(lost.id)  # the joint in the lost part's end-zone frame
        side = j.side_of(lost.id)
        u = points[far].mean(0) - xj
        if float(u.norm()) < float(hw[i]):
            return False
        u = u / u.norm()
        # the model's +y axis points from the joint end (side) towards the free end
        u = u if side < 0 else -u
        p = lost.params
        angle = torch.atan2(-u[0], u[1]).reshape(1)
        straight = p._replace(pose=p.pose._replace(rotation=angle),
                              deformation=p.deformation._replace(b0=torch.zeros_like(p.deformation.b0)))
        R, c = _frame_of(straight, side)
        shift = xj - (c[0] + R[0] @ pj)
        lost.params = straight._replace(pose=straight.pose._replace(translation=straight.pose.translation + shift))
        lost.pose_filter, lost.prev, lost.coasting = None, None, False
        self._unexplained = 0
        return True

    def _restart_lost(self, points: Tensor, match, *, occluded: bool = False) -> bool:
        """Start a lost lone part again from the contour's moments
        (``TrackerOptions.lost_fraction``); returns whether it was (the frame is then
        fitted again, as a first frame is)."""
        o = self.options
        if o.lost_fraction is None or len(self.parts) != 1:
            self._lost = 0
            return False
        if occluded:
            return False  # an occluded frame neither counts nor breaks the count
        part = self.parts[0]
        far, hw = self._far_from_outlines(match)
        self._lost = self._lost + 1 if float(far.to(hw.dtype).mean()) >= o.lost_fraction else 0
        if self._lost < o.lost_frames:
            return False
        part.params = init_from_moments(points.unsqueeze(0))
        part.prev, part.pose_filter, part.coasting, part.coast_frames = None, None, False, 0
        part.theta_history, part.kinks = [], []  # its bend and kinks so far were the lost fit's
        self._lost = 0
        self.restarts += 1
        return True

    def _replace_off_object(self, points: Tensor, *, occluded: bool = False) -> bool:
        """Put a middle part whose axis has left the object back between its joints
        (``TrackerOptions.off_object_frames``); returns whether one was moved."""
        o = self.options
        if o.off_object_frames is None or len(self.parts) < 3 or occluded:
            return False
        params = cat_params([part.params for part in self.parts])
        hl = params.half_length()
        ys = torch.linspace(-0.8, 0.8, 9, dtype=hl.dtype, device=hl.device) * hl.unsqueeze(-1)
        q = _centreline(params, ys).reshape(-1, 2)  # (9 K, 2)
        inside = _inside_polygon(q, points)
        if self._border is not None:
            # a sample whose nearest outline point is on the image border may lie beyond it
            near = torch.cdist(q, points).argmin(-1)
            inside = inside | self._border[near]
        inside = inside.reshape(len(self.parts), -1).to(points.dtype).mean(-1)
        moved = False
        for k, part in enumerate(self.parts):
            part.off_object = part.off_object + 1 if float(inside[k]) < 0.5 else 0
            if moved or part.off_object < o.off_object_frames:
                continue
            seen = [(j, other) for j, other in self._seen_joints(part.id) if j.established]
            ends = {j.side_of(part.id): self._joint_point(j, other) for j, other in seen}
            if set(ends) != {-1, 1}:
                continue
            u = ends[1] - ends[-1]
            if float(u.norm()) < float(part.params.half_width()[0]):
                continue
            u = u / u.norm()
            p = part.params
            straight = p._replace(pose=p.pose._replace(rotation=torch.atan2(-u[0], u[1]).reshape(1)),
                                  deformation=p.deformation._replace(b0=torch.zeros_like(p.deformation.b0)))
            part.params = straight
            own = torch.stack([self._joint_point(j, part.id) for j, _ in seen]).mean(0)
            target = torch.stack([self._joint_point(j, other) for j, other in seen]).mean(0)
            part.params = straight._replace(pose=straight.pose._replace(
                translation=straight.pose.translation + (target - own)))
            part.pose_filter, part.prev, part.coasting, part.off_object = None, None, False, 0
            self.replaced += 1
            moved = True
        return moved

    # ------------------------------------------------------------------ prediction, gating
    def _pose_noise(self, p: PartParams) -> tuple[Tensor, Tensor]:
        """Measurement variances ``(3,)`` and process spectral densities ``(3,)`` of a part's pose."""
        o = self.options
        hw = p.half_width()[0]
        hl = p.half_length()[0]
        meas = torch.stack([(o.pose_noise * hw) ** 2, (o.pose_noise * hw) ** 2, (o.pose_noise * hw / hl) ** 2])
        proc = torch.stack([(o.motion_noise * hw) ** 2, (o.motion_noise * hw) ** 2, (o.motion_noise * hw / hl) ** 2])
        return meas, proc

    def _predict(self) -> tuple[PartParams, list]:
        """Each part's predicted parameters (its pose through its Kalman filter, constant
        velocity) and the predicted pose covariance ``(3, 3)`` (None for a new part)."""
        preds, covs = [], []
        for part in self.parts:
            if part.pose_filter is None:
                preds.append(_extrapolate(part.params, part.prev, self.options.velocity_damping))
                covs.append(None)
                continue
            _, proc = self._pose_noise(part.params)
            F, Q = constant_velocity(3, 1.0, q=proc)
            st = ekf_predict(part.pose_filter, None, Q, F=F)
            part.pose_filter = st
            x = st.x
            pose = Pose(x[:2].reshape(1, 2), x[2].reshape(1))
            preds.append(part.params._replace(pose=pose))
            covs.append(st.P[:3, :3])
        return cat_params(preds), covs

    def _gate(self, points: Tensor, init: PartParams, covs: list, u_s: Tensor, *,
              occluded: bool = False) -> Tensor | None:
        """``(K, N)`` bool: data inside each part's chi-square gate around its predicted
        contour (the search region; ``u_s (K, n_samples)`` its samples' model coordinates).
        ``occluded``: the frame is known to be occluded (a lone part's gate then allows
        nothing for its misfit, ``TrackerOptions.gate_misfit``). None when gating is off or
        nothing is predicted."""
        o = self.options
        if o.gate_prob is None or all(c is None for c in covs):
            return None
        K = len(covs)
        with torch.no_grad():
            samples = part_points(init, u_s)
            corr = closest_points(points.unsqueeze(0).expand(K, -1, -1), samples, search="vertex")
        thr = _chi2_1(o.gate_prob)
        accept = torch.ones(K, points.shape[0], dtype=torch.bool, device=points.device)
        for k, P in enumerate(covs):
            if P is None:
                continue
            p = init.select(slice(k, k + 1))
            meas, _ = self._pose_noise(p)
            lever2 = (points - p.pose.translation).square().sum(-1)
            # normal-distance variance: shape change (a fraction of the width) + position
            # + lever arm x angle
            hw = p.half_width()[0]
            # allowance for the shape change the pose filter does not predict (a
            # fraction of the width) and, for a lone part in a frame not known to be
            # occluded, for its own last error of fit (a model that explains its data
            # only to r px cannot predict them better: without it, a part whose shape
            # falls behind its data gates out its own contour, fits what is left and
            # loses the rest; with neighbours, a part's misfit is often their data, and
            # a wider gate would take more of them; in an occluded frame the gate is
            # what keeps the occluder's edges out), plus the predicted pose's uncertainty
            hist = self.parts[k].rms_history
            misfit = hist[-1] if o.gate_misfit and K == 1 and hist and not occluded else 0.0
            var = (o.gate_width * hw) ** 2 + misfit ** 2 + 0.5 * (P[0, 0] + P[1, 1]) + lever2 * P[2, 2]
            accept[k] = corr.sq_dist[k] / var <= thr
            if self.parts[k].coast_frames >= o.max_coast:
                accept[k] = True  # coasted too long: search everywhere again
        return accept

    def _filter(self, predicted: PartParams) -> None:
        """Update each part's pose filter with its fitted pose (a coasting part keeps the
        prediction); new parts start a filter at their first fitted pose."""
        for part in self.parts:
            p = part.params
            z = torch.cat([p.pose.translation[0], p.pose.rotation])
            meas, _ = self._pose_noise(p)
            if part.pose_filter is None:
                x = torch.cat([z, torch.zeros_like(z)])
                if part.prev is not None and part.prev.pose.translation.shape == p.pose.translation.shape:
                    x[3:5] = p.pose.translation[0] - part.prev.pose.translation[0]
                    x[5] = wrap_angle(p.pose.rotation - part.prev.pose.rotation)[0]
                P = torch.diag(torch.cat([meas, 4.0 * meas]))
                part.pose_filter = GaussianState(x, P)
                continue
            if part.coasting:
                continue
            res = ekf_update(part.pose_filter, z, None, torch.diag(meas), H=torch.eye(3, 6, dtype=z.dtype),
                             residual=_pose_residual)
            part.pose_filter = res.state

    def _store(self, model: PartModel, rms: Tensor, *, record: bool = True) -> None:
        fitted = model.params.detach()
        for i, part in enumerate(self.parts):
            new = fitted.select(slice(i, i + 1))
            if record or not part.rms_history:
                # a part's previous parameters are those of a previous frame's fit: a
                # part fitted for the first time started from a guess (the contour's
                # moments, a split's measurements), whose difference from the fit is no motion
                part.prev = part.params if record and part.rms_history else None
                part.rms_history.append(float(rms[i]))
                part.theta_history.append(float(new.bending_angle()[0]))
            else:
                part.rms_history[-1] = float(rms[i])
            part.params = new

    # ------------------------------------------------------------------ monitor / split
    def _monitor(self, points: Tensor, model: PartModel, weights: Tensor, t: int, match, *,
                 occluded: bool = False) -> SplitEvent | None:
        o = self.options
        if len(self.parts) + 1 > o.max_parts:
            return None
        sm, corr = match
        best = None
        gap = self._near_gap(points, self._border)
        for i, part in enumerate(self.parts):
            p = part.params
            hw = float(p.half_width()[0])
            hl = float(p.half_length()[0])
            # undeformed major-axis coordinate at each datum's nearest point (between samples)
            t_i = torch.remainder(corr.t[i], o.n_samples)
            i0 = torch.floor(t_i).long().clamp_max(o.n_samples - 1)
            f = t_i - i0.to(t_i.dtype)
            my = torch.lerp(sm.model_y[i][i0], sm.model_y[i][torch.remainder(i0 + 1, o.n_samples)], f)
            side = None
            if o.kink_both_sides:
                # which side of the axis each datum's nearest model point is on
                mx = part_primitive(p, sm.u[i:i + 1])[0, :, 0]
                side = torch.lerp(mx[i0], mx[torch.remainder(i0 + 1, o.n_samples)], f) > 0
            # the corner at a known joint is not a new kink: ignore the data around it
            wi = weights[i].clone()
            if gap is not None:
                wi = wi.masked_fill(gap(o.thresholds.kink_window * hw), 0.0)
            wi = wi.masked_fill(self._joint_corners(part, points), 0.0)
            rms = part.rms_history[-1]
            baseline = part.baseline(o.baseline_frames)  # criterion 1's: its parent's where lower
            b1, b2 = self._kink_zone(part, occluded=occluded)
            prof = kink_profile(points, my, b1=b1, b2=b2,
                                half_length=hl, half_width=hw, thresholds=o.thresholds, weights=wi, side=side)
            turning, ky = strongest_kink(prof, my)
            # criterion 1 looks at the error of fit where the kink is as well: on a long
            # part a kink raises the residuals of a few data, hardly the whole part's rms
            if math.isfinite(ky):
                near = (wi >= 0.5) & ((my - ky).abs() <= (o.thresholds.kink_window + 1.0) * hw)
                rms = _with_kink_rms(rms, corr.sq_dist[i], near)
            rep = evaluate_split(rms=rms, baseline=baseline,
                                 theta_history=part.theta_history, half_width=hw, turning=turning, kink_y=ky,
                                 thresholds=o.thresholds, misfit_bend=not occluded,
                                 misfit_baseline=part.baseline(o.baseline_frames, own=True))
            part.report = rep
            persistent = self._kink_persists(part, prof, my, rep, hw)
            if part.age <= max(o.min_age, o.baseline_frames) or hl < 3.0 * hw:
                continue
            if (rep.split and o.joint_clearance is not None
                    and self._near_joint(part, rep.kink_y, o.joint_clearance * hw)):
                continue  # taken for the known joint's corner
            if rep.split and persistent and (best is None or rep.turning > best[1].turning):
                if self._bending_explains(part, points, weights[i], rep, hw, near if math.isfinite(ky) else None):
                    continue  # a smoothly bending body, under-bent by the stiffness
                best = (i, rep)
        if best is None:
            return None
        return self._split(best[0], best[1].kink_y, t, points)

    def _kink_zone(self, part: Part, *, occluded: bool = False) -> tuple[float, float]:
        """The stretch ``(b1, b2)`` of part ``part``'s major axis where criterion 3 looks for
        a kink: its bending zone, or the whole part (``-hl, hl``) while its latest error of
        fit is a misfit (:func:`~torch_artseg.segmentation.criteria.is_misfit` against its
        own baseline) yet under its half-width, in a frame not known to be occluded.

        A part over bends of opposite signs (a Z) fits them with one that cancels, its
        bending zone anywhere. A part whose data lie beyond its half-width on average has
        lost them (slid off its link): a corner of what it now overlaps is not its kink."""
        o = self.options
        p = part.params
        b1, b2 = float(p.deformation.b1[0]), float(p.deformation.b2[0])
        if occluded or not part.rms_history:
            return b1, b2
        hw, hl = float(p.half_width()[0]), float(p.half_length()[0])
        rms = part.rms_history[-1]
        if is_misfit(rms, part.baseline(o.baseline_frames, own=True), hw, o.thresholds) and rms < hw:
            return -hl, hl
        return b1, b2

    def _bending_explains(self, part: Part, points: Tensor, weights: Tensor, report: CriteriaReport,
                          half_width: float, near: Tensor | None) -> bool:
        """Whether ``part``'s data (``points (N, 2)``, its force ``weights (N,)``) are those
        of a smoothly bending body: fitted again from its parameters without the bending
        stiffness (``TrackerOptions.bend_check_iterations`` steps), the error of fit meets
        criterion 1's bound and the bend puts ``report.turning`` under criterion 3's
        threshold. False for a part whose own baseline error (not its parent's,
        ``TrackerOptions.inherit_baseline``) is beyond ``thresholds.misfit_error``
        half-widths: it has never fitted one body, and criterion 1 cannot tell there.
        ``near``: optional ``(N,)`` bool, the data around the kink, whose rms counts as
        well (as in the monitor)."""
        o = self.options
        th = o.thresholds
        if o.bend_check_iterations is None:
            return False
        if th.misfit_error is not None and part.baseline(o.baseline_frames, own=True) > th.misfit_error * half_width:
            return False  # its baseline is a misfit already: it never fitted one body
        if self._border is not None:
            weights = weights.masked_fill(self._border, 0.0)
        with torch.enable_grad():
            model = PartModel.from_params(part.params, n_nodes=None, max_squareness=o.max_squareness)
            model.set_zone_margin(self._zone_margins([part.id], part.params))
            u_s = contour_u_even(part.params.shape, o.n_samples)
            fit_model(model, points.unsqueeze(0), weights=weights.unsqueeze(0),
                      options=self._fit_options(o.bend_check_iterations), samples_u=u_s)
        with torch.no_grad():
            d2 = closest_points(points.unsqueeze(0), model(u_s), search="vertex").sq_dist[0]
            rms = float(torch.sqrt((weights * d2).sum() / weights.sum().clamp_min(1e-12)))
            if near is not None:
                rms = _with_kink_rms(rms, d2, near)
            g = model.params.deformation
            theta = float(g.b0[0] * (g.b2[0] - g.b1[0]))
        # criteria 1 and 3 of that fit (its bend alone: no rate, no misfit stand-in)
        free = evaluate_split(rms=rms, baseline=report.baseline, theta_history=[theta], half_width=half_width,
                              turning=report.turning, kink_y=report.kink_y, thresholds=th, misfit_bend=False)
        return not free.error and not free.kink

    def _joint_corners(self, part: Part, points: Tensor) -> Tensor:
        """``(N,)`` bool: the data around the joints of ``part``, whose corners are not new kinks.

        A datum is in a joint's corner when it lies within ``(kink_window + overlap) * hw +
        max(hw, hw_other)`` of either part's copy of the joint (``hw``: this part's
        half-width; ``hw_other``: the joint's other part's). The corner spans the wider
        part's cross-section: a thin link meets a thick neighbour's outline up to the
        neighbour's half-width from the joint (the turning window and the overlap add this
        part's own scale). Both copies count: before the joint is established they may
        disagree (a part sliding along its axis carries its copy).
        """
        o = self.options
        hw = float(part.params.half_width()[0])
        out = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
        for j in self.joints:
            if part.id not in (j.a, j.b):
                continue
            other = float(self.part(j.other(part.id)).params.half_width()[0])
            reach = (o.thresholds.kink_window + o.overlap) * hw + max(hw, other)
            for pid in (j.a, j.b):
                out |= (points - self._joint_point(j, pid)).norm(dim=-1) < reach
        return out

    def _kink_persists(self, part: Part, profile: Tensor, model_y: Tensor, report: CriteriaReport,
                       half_width: float) -> bool:
        """Record this frame's kink profile of ``part`` (``(N,)`` strengths and model y, with
        its ``report``) and say whether its kink persists: each of the ``kink_frames - 1``
        monitored frames before saw a kink (criterion 3) within 1.5 half-widths of
        ``report.kink_y`` (a single frame's kink on a thin part can be contour noise). Every
        kink of those frames counts, not only the strongest: a part over two joints sees
        both turn."""
        back = self.options.kink_frames - 1
        earlier = part.kinks[-back:] if back else []
        part.kinks = (part.kinks + [(profile, model_y, report)])[-max(back, 1):]
        return len(earlier) == back and all(
            self._kink_near((k, y), r, report.kink_y, 1.5 * half_width) for k, y, r in earlier)

    def _kink_near(self, kinks: tuple, report: CriteriaReport, y: float, dist: float) -> bool:
        """Whether a frame's kink profile ``kinks`` (of :func:`kink_profile`, with that
        frame's ``report``) holds a kink (criterion 3) within ``dist`` of model ``y``."""
        if not math.isfinite(y):
            return False
        strength, my = kinks
        near = (my - y).abs() <= dist
        return bool(near.any()) and float(strength[near].max()) >= kink_threshold(report.theta, self.options.thresholds)

    @staticmethod
    def _near_gap(points: Tensor, border: Tensor | None = None):
        """None for a contour without gaps, else ``f(reach) -> (N,) bool``: the points within
        ``reach`` px (along the contour) of a gap, where its turning is meaningless.
        ``border``: optional ``(N,)`` bool, points on the image border, which count as a
        gap (the outline's corners there are the picture's, not the object's)."""
        d = (points.roll(-1, 0) - points).norm(dim=-1)  # d[i]: from point i to i + 1
        spacing = float(d.median())
        ends = torch.nonzero(d > 4.0 * spacing).flatten()
        if border is not None:
            ends = torch.cat([ends, torch.nonzero(border).flatten()])
        if ends.numel() == 0:
            return None
        N = points.shape[0]

        def near(reach: float) -> Tensor:
            k = int(math.ceil(reach / max(spacing, 1e-9))) + 1
            idx = torch.arange(-k + 1, k + 1, device=points.device)
            out = torch.zeros(N, dtype=torch.bool, device=points.device)
            out[torch.remainder(ends[:, None] + idx[None, :], N).flatten()] = True
            return out

        return near

    def _near_joint(self, part: Part, kink_y: float, dist: float) -> bool:
        """Whether a kink at model ``y = kink_y`` of ``part`` lies within ``dist`` (px,
        along its axis) of one of the part's joints."""
        R, c = _frame_of(part.params)
        for j in self.joints:
            if part.id in (j.a, j.b):
                y = float((R[0].T @ (self._joint_point(j, part.id) - c[0]))[1])
                if abs(y - kink_y) < dist:
                    return True
        return False

    def _split(self, i: int, kink_y: float, t: int, points: Tensor) -> SplitEvent:
        o = self.options
        part = self.parts[i]
        p = part.params
        dtype, dev = p.pose.translation.dtype, p.pose.translation.device
        L = p.half_length()
        hw = p.half_width()
        ys = torch.stack([-L[0], torch.as_tensor(kink_y, dtype=dtype, device=dev), L[0]])
        world = _centreline(p, ys.unsqueeze(0))  # (1, 3, 2)
        R, c = _frame_of(p)
        end_a, knot, end_b = world[0, 0], world[0, 1], world[0, 2]
        ov = o.overlap * hw[0]
        children = []
        for start, stop in ((end_a, knot), (knot, end_b)):
            d = stop - start
            length = d.norm().clamp_min(1e-6)
            u = d / length
            # extend each new part past the kink by the overlap
            if start is knot:
                start = start - ov * u
            else:
                stop = stop + ov * u
            centre = 0.5 * (start + stop)
            half = 0.5 * (stop - start).norm()
            angle = torch.atan2(-u[0], u[1]).reshape(1)
            one = torch.ones(1, dtype=dtype, device=dev)
            half1 = half.reshape(1)
            children.append(PartParams(
                Pose(centre.reshape(1, 2), angle),
                Shape(one, (hw / p.shape.a0).reshape(1), half1, None, p.shape.eps.clone()),
                GlobalDeformation(torch.zeros(1, dtype=dtype, device=dev), torch.zeros(1, dtype=dtype, device=dev),
                                  -0.35 * half1, 0.35 * half1), None))
        children = [self._measure_width(ch, points) for ch in children]
        # the free end of each new part where its data end (the parent's length along a
        # bent or offset chain need not split into the two links' lengths)
        if o.measure_free_ends:
            ends = {j.side_of(part.id) for j in self.joints if part.id in (j.a, j.b)}
            children = [children[0] if -1 in ends else self._measure_free_end(children[0], points, -1, knot),
                        children[1] if 1 in ends else self._measure_free_end(children[1], points, 1, knot)]
        ida, idb = self._next_part, self._next_part + 1
        self._next_part += 2
        inherited = part.baseline(o.baseline_frames) if o.inherit_baseline and part.rms_history else None
        pa = Part(ida, part.id, t, children[0], inherited_baseline=inherited)
        pb = Part(idb, part.id, t, children[1], inherited_baseline=inherited)
        held = {(j.id, side): self._joint_point(j, part.id) for j in self.joints for side in ("a", "b")
                if getattr(j, side) == part.id}
        self.parts[i:i + 1] = [pa, pb]
        # joints of the old part move to the child holding them
        for j in self.joints:
            for side in ("a", "b"):
                if getattr(j, side) != part.id:
                    continue
                xw = held[(j.id, side)]
                y_in_parent = float((R[0].T @ (xw - c[0]))[1])
                child, cp = (pa, children[0]) if y_in_parent < kink_y else (pb, children[1])
                keep = not o.restart_joint_history
                if not keep and not j.established:
                    # not yet established: no estimate to start again from. The parent's
                    # frames still tell how far the joint has turned, but not where it is
                    # (the parent's zone frame need not have moved rigidly with the child)
                    keep = True
                    j.stale = len(j.frames)
                if not keep:
                    # the parent's zone frame need not have moved rigidly with the child
                    # (its bending zone may hold the next joint): the joint is solved
                    # again from the frames to come
                    j.frames.clear()
                    j.seen.clear()
                    j.ages.clear()
                    j.stale = 0
                    j.reestimate = j.established
                reattach_joint_end(j, side, child.id, xw, p, cp, _frame_of)
                if not keep:
                    j.before_split = torch.cat([j.p_a, j.p_b])
        Ra, ca = _frame_of(children[0], 1)
        Rb, cb = _frame_of(children[1], -1)
        self.joints.append(Joint(self._next_joint, ida, idb, t, Ra[0].T @ (knot - ca[0]), Rb[0].T @ (knot - cb[0])))
        self._next_joint += 1
        ev = SplitEvent(t, part.id, (ida, idb))
        self.splits.append(ev)
        return ev

    @staticmethod
    def _measure_width(p: PartParams, points: Tensor) -> PartParams:
        """Half-width of a new part from its side data (fleshy parts differ in width): of
        the data that project onto the axis' interior, half the distance between the median
        offsets of the two sides. (The median distance to the axis of both sides together
        is pulled towards the nearer side where the axis, a chord of the parent's bent
        centreline, runs off the link's middle: 5.8 and 13.6 px sides gave 8.8 px for a
        link of radius 13.9.) With fewer than 4 data on a side, the median distance."""
        R, c = _frame_of(p)
        q = (points - c[0]) @ R[0]
        hl, hw = float(p.half_length()[0]), float(p.half_width()[0])
        side = (q[:, 1].abs() < hl - 2.0 * hw) & (q[:, 0].abs() < 2.0 * hw)
        if int(side.sum()) < 8:
            return p
        x = q[side, 0]
        if int((x < 0).sum()) >= 4 and int((x > 0).sum()) >= 4:
            w = 0.5 * (x[x > 0].median() - x[x < 0].median())
        else:
            w = x.abs().median()
        w = w.clamp(0.5 * hw, 1.5 * hw)
        return p._replace(shape=p.shape._replace(a1=(w / p.shape.a0[0]).reshape(1)))

    @staticmethod
    def _measure_free_end(p: PartParams, points: Tensor, side: int, knot: Tensor, *,
                          tolerance: float = 1.0) -> PartParams:
        """Move a new part's free end (model ``y`` of sign ``side``) to where its data end:
        the farthest datum along its axis within its width band, on its side of the kink
        (at least a half-width away from it); the end at the kink stays. An end within
        ``tolerance`` half-widths of where its data end is kept as it is (the parent's
        fit placed it well; only a clear overshoot or shortfall is corrected)."""
        R, c = _frame_of(p)
        q = (points - c[0]) @ R[0]
        hl, hw = float(p.half_length()[0]), float(p.half_width()[0])
        yk = float(((knot - c[0]) @ R[0])[1])
        band = (q[:, 0].abs() < 1.5 * hw) & (side * (q[:, 1] - yk) > hw)
        if int(band.sum()) < 8:
            return p
        y_free = float((side * q[band, 1]).max()) * side
        if abs(y_free - side * hl) <= tolerance * hw:
            return p
        y_fixed = -side * hl
        half = 0.5 * abs(y_free - y_fixed)
        if half < 2.0 * hw:
            return p
        mid = 0.5 * (y_free + y_fixed)
        centre = c[0] + R[0][:, 1] * mid
        b = half * 0.35
        dtype, dev = centre.dtype, centre.device
        half_t = torch.as_tensor([half], dtype=dtype, device=dev)
        return p._replace(pose=p.pose._replace(translation=centre.reshape(1, 2)),
                          shape=p.shape._replace(a2=half_t / p.shape.a0),
                          deformation=p.deformation._replace(b1=-b * torch.ones_like(half_t),
                                                             b2=b * torch.ones_like(half_t)))

    # ------------------------------------------------------------------ joints
    def part(self, pid: int) -> Part:
        for p in self.parts:
            if p.id == pid:
                return p
        raise KeyError(pid)

    def _joint_point(self, j: Joint, pid: int) -> Tensor:
        """World position of joint ``j`` as carried by part ``pid``."""
        return self._carried_point(j, pid)[0]

    def _carried_point(self, j: Joint, pid: int) -> tuple[Tensor, Tensor]:
        """Joint ``j`` as carried by part ``pid``: its world position ``(2,)`` and the
        rotation ``(2, 2)`` of the end-zone frame that carries it."""
        R, c = _frame_of(self.part(pid).params, j.side_of(pid))
        return c[0] + R[0] @ j.point_in(pid), R[0]

    def joint_position(self, j: Joint) -> Tensor:
        """World position ``(d,)``: the joint's point on each part, combined by the inverse of
        each one's covariance (the noise model of the joint's equations, ``_joint_noise``):
        a part whose both ends are joints (a middle link) is located along its axis only by
        them and may slide along it, so its point counts there for little; two parts of one
        joint each, of equal widths, give the midpoint."""
        xs, ws = [], []
        for pid in (j.a, j.b):
            x, R = self._carried_point(j, pid)
            xs.append(x)
            ws.append(torch.linalg.inv(self._carried_noise(pid, R)))
        return torch.linalg.solve(ws[0] + ws[1], ws[0] @ xs[0] + ws[1] @ xs[1])

    def _carried_noise(self, pid: int, R: Tensor) -> Tensor:
        """Covariance ``(..., 2, 2)`` of a joint's point carried by part ``pid`` with zone
        rotations ``R (..., 2, 2)``: ``joint_noise`` half-widths, but ``joint_axial_noise``
        along the axis of a part whose both ends are joints (a middle link: only they
        locate it there)."""
        o = self.options
        hw = float(self.part(pid).params.half_width()[0])
        middle = sum(pid in (k.a, k.b) for k in self.joints) >= 2
        axial = o.joint_axial_noise if middle else o.joint_noise
        return link_point_noise(R, o.joint_noise * hw, axial * hw)

    def _joint_noise(self, j: Joint, Ra: Tensor, Rb: Tensor) -> tuple[Tensor, Tensor, float]:
        """Per-frame residual covariance ``(T, 2, 2)`` of seed eq. (8) for joint ``j`` with
        the parts' zone rotations ``Ra, Rb (T, 2, 2)``, the prior precision ``(4, 4)`` of
        ``[p_a; p_b]`` and the smaller half-width.

        Each part's position is uncertain by ``joint_noise`` half-widths; a part whose both
        ends are joints (a middle link) is located along its axis only by them, so by
        ``joint_axial_noise`` half-widths there. The prior (``joint_axis_prior`` half-widths,
        None: none) holds the joint near each part's centreline."""
        o = self.options
        noise, prec, hws = 0.0, torch.zeros(4, 4, dtype=Ra.dtype, device=Ra.device), []
        for n, (pid, R) in enumerate(((j.a, Ra), (j.b, Rb))):
            hw = float(self.part(pid).params.half_width()[0])
            hws.append(hw)
            noise = noise + self._carried_noise(pid, R)
            if o.joint_axis_prior is not None:
                prec[2 * n, 2 * n] = 1.0 / (o.joint_axis_prior * hw) ** 2
        return noise, prec, min(hws)

    def _settle_scale(self, ages: list) -> Tensor:
        """``(T,)`` variance factors of a joint's frames, the younger part's ``ages`` at
        each: a part's pose in its first ``joint_settle_frames`` frames after a split is
        still settling (its shape and its share of the data adapt), poorer evidence for the
        joint: ``joint_settle_scale`` squared there, 1 after."""
        return torch.tensor([self._settle_factor(a) for a in ages], dtype=torch.float64)

    def _settle_factor(self, age: int) -> float:
        """The variance factor of one frame of :meth:`_settle_scale`."""
        o = self.options
        return o.joint_settle_scale ** 2 if age < o.joint_settle_frames else 1.0

    def _crossing_update(self, state: GaussianState, Ra: Tensor, ca: Tensor, Rb: Tensor, cb: Tensor,
                         hw: float, *, fit: float = 0.0) -> GaussianState:
        """The joint's coordinates along both parts' axes ``(p_a[1], p_b[1])`` measured
        where the axes cross (:func:`~torch_artseg.segmentation.joints.axes_crossing`, each
        axis uncertain by ``joint_crossing`` half-widths across itself, or by ``fit``, the
        parts' larger error of fit in pixels, where that is more), after a random walk of
        ``joint_slide_noise`` half-widths along them. ``Ra, Rb (2, 2)``, ``ca, cb (2,)``:
        the joint's zone frames this frame; ``hw``: the smaller half-width."""
        o = self.options
        return crossing_update(state, Ra, ca, Rb, cb, lateral=max(o.joint_crossing * hw, fit),
                               slide=o.joint_slide_noise * hw, min_sin=o.joint_crossing_min_sin)

    def _solve_history(self, j: Joint, prior: GaussianState | None = None) -> JointEstimate | None:
        """The joint from its recorded frames (robust MAP, seed eq. 8) when they hold
        enough relative rotation (or with ``prior``, the joint's estimate before its part
        split, at least 3 frames) and fit a joint; None otherwise. Sets ``j.residual``.
        The ``j.stale`` leading frames (from before a part split) count towards the
        rotation only; at least 3 frames after them are needed."""
        o = self.options
        if len(j.frames) - j.stale < 3:
            return None
        R0 = torch.stack([f[0] for f in j.frames])
        c0 = torch.stack([f[1] for f in j.frames])
        R1 = torch.stack([f[2] for f in j.frames])
        c1 = torch.stack([f[3] for f in j.frames])
        seen = torch.tensor(j.seen, device=c0.device)
        spread = _rotation_spread(R0, R1, seen if int(seen.sum()) >= 3 else None)
        if spread < o.joint_min_rotation and prior is None:
            prior = self._still_prior(j, R0, R1, seen)
            if prior is None:
                return None
            if o.joint_still_motion is not None and spread >= o.joint_still_motion:
                # it turned enough to be located by its motion, which places it better
                # than the split's kink (a single frame's corner, up to a half-width off
                # along the part where the links' widths differ)
                prior = None
        noise, prec, _ = self._joint_noise(j, R0, R1)
        noise = noise * self._settle_scale(j.ages).to(noise.dtype).reshape(-1, 1, 1)
        mean = None
        if prior is not None:
            old = torch.linalg.inv(prior.P)
            prec = prec + old
            mean = torch.linalg.solve(prec, old @ prior.x)
        evidence = seen.clone()
        evidence[:j.stale] = False  # frames from before a part split locate nothing
        rob = solve_joint_robust(R0, c0, R1, c1, noise=noise, prior_precision=prec, prior_mean=mean,
                                 mask=evidence)
        # the motion must be consistent with a joint: the residual, measured against each
        # frame's noise (a middle link may slide along its axis), within joint_max_residual
        # half-widths for two parts of isotropic joint_noise
        if float(rob.whitened) * math.sqrt(2.0) * o.joint_noise > o.joint_max_residual:
            return None
        j.residual = float(rob.estimate.residual)
        return rob.estimate

    def _still_prior(self, j: Joint, R0: Tensor, R1: Tensor, seen: Tensor) -> GaussianState | None:
        """The split's kink as the prior of a joint whose parts have stopped turning
        (``TrackerOptions.joint_still_frames``), None while they may still turn. ``R0, R1
        (T, d, d)``: the joint's recorded zone rotations; ``seen (T,)`` bool: its frames that
        locate it."""
        o = self.options
        if o.joint_still_frames is None:
            return None
        idx = torch.nonzero(seen).flatten()
        idx = idx[idx >= j.stale][-o.joint_still_frames:]
        if idx.numel() < o.joint_still_frames:
            return None
        rel = _relative_turn(R0[idx], R1[idx])
        if float(rel.max() - rel.min()) >= o.joint_still_rotation:
            return None
        hw = min(float(self.part(pid).params.half_width()[0]) for pid in (j.a, j.b))
        x = torch.cat([j.p_a, j.p_b])
        return GaussianState(x, torch.eye(x.numel(), dtype=x.dtype, device=x.device) * (o.joint_still_noise * hw) ** 2)

    def _blind_for_joints(self, part: Part, *, occluded: bool = False) -> bool:
        """Whether ``part``'s pose in this frame says nothing of its joints: it coasts (its
        pose is a prediction), or, in a frame not known to be ``occluded``, its latest error
        of fit is beyond ``TrackerOptions.joint_lost_fit`` half-widths (it has not found its
        link; behind an occluder the error counts the occluder's cut)."""
        if part.coasting:
            return True
        lim = self.options.joint_lost_fit
        if lim is None or occluded or not part.rms_history:
            return False
        return part.rms_history[-1] > lim * float(part.params.half_width()[0])

    def _update_joints(self, t: int, *, occluded: bool = False, clear: set[int] | frozenset = frozenset()) -> None:
        """Record the joints' part frames, establish joints, refine established ones.
        ``occluded``: the caller knows this frame's contour is cut by an occluder: its
        frames are left out of the joint's solution and no joint is established on it,
        but for the joints whose parts are both in ``clear``, the ids of the parts clear
        of the occluder (:meth:`_clear_of_occluder`).
        A joint whose part split (``Joint.reestimate``) is solved again from the frames
        since then, once they hold enough rotation; the filter goes on from there."""
        o = self.options
        for j in self.joints:
            pa, pb = self.part(j.a), self.part(j.b)
            Ra, ca = _frame_of(pa.params, j.side_a)
            Rb, cb = _frame_of(pb.params, j.side_b)
            j.frames.append((Ra[0], ca[0], Rb[0], cb[0]))
            blind = self._blind_for_joints(pa, occluded=occluded) or self._blind_for_joints(pb, occluded=occluded)
            # an occluded frame sees a joint whose two parts are clear of the occluder
            hidden = occluded and not (j.a in clear and j.b in clear)
            j.seen.append(not (blind or hidden))
            j.ages.append(min(pa.age, pb.age))
            hw = float(torch.minimum(pa.params.half_width(),
                                     pb.params.half_width())[0])
            if not j.established or j.reestimate:
                prior = None
                if j.reestimate:
                    # the estimate from before the split, loosely: the new frames correct it
                    # where they determine the joint
                    sig2 = (o.joint_resplit_noise * hw) ** 2
                    prior = GaussianState(j.before_split, torch.eye(4, dtype=ca.dtype, device=ca.device) * sig2)
                sol = None if hidden else self._solve_history(j, prior)
                if sol is not None:
                    j.p_a, j.p_b = sol.p0, sol.p1
                    P = sol.covariance
                    j.state = GaussianState(torch.cat([sol.p0, sol.p1]), 0.5 * (P + P.T))
                    if j.established_frame is None:
                        j.established_frame = t
                    if j.reestimate:
                        j.reestimate = _rotation_spread(torch.stack([f[0] for f in j.frames]),
                                                        torch.stack([f[2] for f in j.frames])) < o.joint_min_rotation
                    continue
                if not j.established:
                    continue
            if blind:
                continue  # a coasting or lost part's pose does not measure the joint
            if j.state is None:
                sigma2 = (o.joint_noise * hw) ** 2
                j.state = GaussianState(torch.cat([j.p_a, j.p_b]),
                                        torch.eye(4, dtype=ca.dtype, device=ca.device) * sigma2 * 4)
            H = torch.cat([Ra[0], -Rb[0]], -1)
            z = cb[0] - ca[0]
            Rm, _, hw = self._joint_noise(j, Ra[0], Rb[0])
            Rm = Rm * self._settle_factor(j.ages[-1])
            Q = torch.eye(4, dtype=z.dtype, device=z.device) * (1e-3 * hw) ** 2
            pred = GaussianState(j.state.x, j.state.P + Q)
            res = ekf_update(pred, z, None, Rm, H=H)
            j.state = res.state
            if o.joint_crossing is not None:
                fit = max(pa.rms_history[-1] if pa.rms_history else 0.0,
                          pb.rms_history[-1] if pb.rms_history else 0.0)
                j.state = self._crossing_update(j.state, Ra[0], ca[0], Rb[0], cb[0], hw, fit=fit)
            j.p_a, j.p_b = j.state.x[:2], j.state.x[2:]
