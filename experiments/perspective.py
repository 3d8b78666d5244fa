"""3D bent fingers seen by a tilted perspective camera: projected-3D fits vs the planar 2D path.

Sequences (:mod:`torch_artseg.data.render3d`): a 3-link finger and a 2-link chain flexing
with parallel hinge axes in the world plane z = 0, seen by a pinhole camera (320 x 240,
fx = fy = 400 px, 250 mm away) whose optical axis is tilted by 0 or 30 degrees from the hinge
axes. Contours: the sub-pixel outline of the silhouette (:func:`torch_artseg.io.extract_contour`
on the rendered coverage), each point labelled with the ground-truth part id just inside it.
The projected-3D path knows the camera (K and extrinsics) and the motion plane
(:class:`~torch_artseg.fitting.projected.MotionPlane`); the 2D path works on the image alone.

(a) Per-frame single-part fits. ``a_whole``: the whole bent object as one part, contour rms
    (px) and the error of the bending angle against the true sum of the joint angles (deg;
    the 2D path measures it in the image). ``a_linkK``: each link's pose estimate of (b):
    contour rms, lateral error of the centre and axis direction error in the image, the
    frame-to-frame spread of the centre's offset along the axis (what matters for the joint;
    the offset itself is arbitrary for an end whose far side is hidden), width error (px), and
    for the 3D path the radius (mm) and 3D axis errors.
(b) ``b_jointJ``: ``solve_joint`` over the frames on the links' poses (3D for the projected
    fits, then projected; 2D on the image for the 2D path): median / max pixel error against
    the true joint's projection, and the SCoRE residual (mm or px).
(c) ``c_pipeline``: the planar 2D active decomposition (:func:`torch_artseg.pipeline.run_sequence`,
    silhouettes given) on 40-frame sequences: parts found and joint errors.
(d) ``d_camera``: the library's perspective path (:func:`torch_artseg.pipeline_camera.run_sequence_camera`:
    only K is given, the motion plane is estimated, no ground-truth labels) next to the 2D
    pipeline on the same 40 frames and the same silhouettes (the rendered masks): parts found,
    joints found (``joints_added_3d``: those the camera path added where the 2D decomposition
    missed a joint between touching parts), joint median / max pixel errors, the plane tilt
    used and whether it was estimated (``plane_estimated`` 1) or the fronto-parallel plane
    kept (0: the tilt did not explain the links' length changes clearly enough).
    ``--only-camera`` runs (d) alone (written to ``perspective_camera.csv`` unless ``--out``
    is given).

Writes ``experiments/out/perspective.csv`` (long format:
``section,sequence,tilt_deg,method,metric,value``) and prints the rows.
Run: ``.venv/bin/python experiments/perspective.py [--seeds 0 1 2] [--frames 24]``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from torch_artseg.data.render3d import Sequence3D, chain_3d, finger_3link_3d
from torch_artseg.fitting import fit_part, init_from_moments
from torch_artseg.fitting.projected import (
    MotionPlane,
    fit_part_projected,
    init_projected,
)
from torch_artseg.geometry.rotations import angle_to_matrix
from torch_artseg.io import contour_normals, extract_contour
from torch_artseg.models.part import PartParams
from torch_artseg.pipeline import run_sequence as run_sequence_2d
from torch_artseg.pipeline_camera import _long  # a straight, flat-sided, longer model (the library's own)
from torch_artseg.segmentation.joints import solve_joint

F64 = torch.float64


def labelled_contours(seq: Sequence3D, spacing: float = 1.0):
    """Per frame: outline points (N, 2) and the part id just inside each point (N,)."""
    out = []
    labels = seq.labels.numpy()
    cov = seq.coverage.numpy()
    H, W = labels.shape[1:]
    for t in range(seq.n_frames):
        pts = extract_contour(labels[t] > 0, score=cov[t], spacing=spacing)
        nrm = contour_normals(pts, half_window=2)
        ids = np.zeros(len(pts), dtype=np.int64)
        for depth in (1.0, 1.5, 2.5, 3.5):  # the first non-background label inwards
            q = np.rint(pts - depth * nrm).astype(np.int64)
            q[:, 0] = q[:, 0].clip(0, W - 1)
            q[:, 1] = q[:, 1].clip(0, H - 1)
            lab = labels[t][q[:, 1], q[:, 0]]
            ids = np.where(ids == 0, lab, ids)
        out.append((pts, ids))
    return out


def link_contours(seq: Sequence3D, k: int, spacing: float = 1.0) -> list[np.ndarray]:
    """Per frame: the closed outline of link ``k``'s ground-truth label region (0-based ``k``).

    Where the region meets the background the outline follows the rendered coverage's 0.5
    level (sub-pixel); across a joint, where it meets another link, it runs half-way between
    the pixel centres of the two labels.
    """
    labels = seq.labels.numpy()
    cov = seq.coverage.numpy()
    out = []
    for t in range(seq.n_frames):
        own = labels[t] == k + 1
        score = np.where(own | (labels[t] == 0), cov[t], 0.0).astype(np.float32)
        out.append(extract_contour(own, score=score, spacing=spacing))
    return out


def pad(point_sets: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(len(p) for p in point_sets)
    x = torch.zeros(len(point_sets), n, 2, dtype=F64)
    m = torch.zeros(len(point_sets), n, dtype=torch.bool)
    for i, p in enumerate(point_sets):
        x[i, : len(p)] = torch.as_tensor(p)
        m[i, : len(p)] = True
    return x, m


def consistent_3d(R: torch.Tensor) -> torch.Tensor:
    """Resolve the superquadric's symmetry (rotation by pi about model z flips x and y) so
    that each frame's y axis agrees with the previous frame's."""
    R = R.clone()
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=R.dtype))
    for t in range(1, R.shape[0]):
        if float((R[t, :, 1] * R[t - 1, :, 1]).sum()) < 0:
            R[t] = R[t] @ flip
    return R


def consistent_2d(angle: torch.Tensor) -> torch.Tensor:
    a = angle.clone()
    for t in range(1, a.shape[0]):
        while a[t] - a[t - 1] > math.pi / 2:
            a[t] -= math.pi
        while a[t] - a[t - 1] < -math.pi / 2:
            a[t] += math.pi
    return a


def angle_diff(a: torch.Tensor, b: torch.Tensor, period: float = math.pi) -> torch.Tensor:
    d = torch.remainder(a - b + period / 2, period) - period / 2
    return d.abs()


def _median_shape(p: PartParams) -> PartParams:
    """The parameters with the shape replaced by its median over the batch (rigid links)."""
    def med(t):
        return None if t is None else t.median(0).values.expand_as(t).clone()

    sh = p.shape
    return p._replace(shape=sh._replace(a1=med(sh.a1), a2=med(sh.a2), a3=med(sh.a3), eps=med(sh.eps)))


def _on_plane(cam, pixels: torch.Tensor) -> torch.Tensor:
    """Pixels ``(N, 2)`` back-projected onto the world plane z = 0, ``(N, 3)``."""
    K = cam.K
    d_cam = torch.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1],
                         torch.ones_like(pixels[:, 0])], -1)
    d = d_cam @ cam.rotation  # world directions
    o = cam.center.expand_as(d)
    lam = -o[:, 2] / d[:, 2]
    return o + lam[:, None] * d


class LinkEstimate(NamedTuple):
    """Per-frame estimate of one link: rotation ``(T, d, d)``, centre ``(T, d)``, radius ``(T,)``
    (world units for the 3D path, pixels for the 2D path) and outline rms ``(T,)`` (pixels)."""

    R: torch.Tensor
    c: torch.Tensor
    radius: torch.Tensor
    rms: torch.Tensor
    seconds: float


def link_poses(seq: Sequence3D, cont, plane: MotionPlane) -> tuple[list[LinkEstimate], list[LinkEstimate]]:
    """Per link: the projected-3D estimates (d = 3) and the 2D estimates (d = 2, pixels).

    Data: the link's pieces of the silhouette outline (its ground-truth-labelled contour
    points; the cut across a joint is no image edge). Initialisation: the moments of the link's
    label-region outline. The base and tip links show a rounded end: a first fit with the
    shape free, then the pose refitted with the shape held at its median over the frames (the
    links are rigid), which pins the model's position along its axis to the rounded end.
    A middle link shows only its two sides, which leave its position along its axis
    undetermined: a long flat-sided model is fitted (orientation, lateral position, width),
    then slid along its axis to the centroid of its label-region outline (back-projected
    onto the motion plane for the 3D path). Both paths get the same data and procedure.
    """
    cam = seq.camera
    K = seq.n_links
    out3, out2 = [], []
    for k in range(K):
        x, m = pad([p[ids == k + 1] for p, ids in cont])
        xr, mr = pad(link_contours(seq, k))
        end = k in (0, K - 1)
        t0 = time.time()
        i3 = init_projected(xr, cam, mask=mr, plane=plane)
        if end:
            r3 = fit_part_projected(x, cam, mask=m, plane=plane, fit_bending=False, init=i3)
            i3 = _median_shape(r3.params)
        else:
            i3 = _long(i3)
        # the middle links' widths are fitted (their region's moments overestimate them)
        r3 = fit_part_projected(x, cam, mask=m, plane=plane, fit_bending=False, fit_shape=not end, init=i3)
        t3 = time.time() - t0
        t0 = time.time()
        i2 = init_from_moments(xr, mask=mr)
        if end:
            r2 = fit_part(x, mask=m, fit_bending=False, init=i2)
            i2 = _median_shape(r2.params)
        else:
            i2 = _long(i2)
        r2 = fit_part(x, mask=m, fit_bending=False, fit_shape=not end, init=i2)
        t2 = time.time() - t0
        p3, p2 = r3.params, r2.params
        R3, c3 = consistent_3d(p3.rotation_matrix()), p3.pose.translation.clone()
        R2, c2 = angle_to_matrix(consistent_2d(p2.pose.rotation)), p2.pose.translation.clone()
        if not end:
            for t in range(seq.n_frames):
                y3, y2 = R3[t, :, 1], R2[t, :, 1]
                P3 = _on_plane(cam, xr[t][mr[t]])
                c3[t] = c3[t] + ((P3 - c3[t]) @ y3).mean() * y3
                P2 = xr[t][mr[t]]
                c2[t] = c2[t] + ((P2 - c2[t]) @ y2).mean() * y2
        out3.append(LinkEstimate(R3, c3, p3.shape.a1, r3.rms, t3))
        out2.append(LinkEstimate(R2, c2, p2.shape.a1, r2.rms, t2))
    return out3, out2


def run_sequence(seq: Sequence3D, rows: list[dict], *, verbose: bool = True) -> None:
    """Sections (a) and (b) on one sequence; appends rows."""
    tilt = round(math.degrees(seq.tilt))
    cam = seq.camera
    plane = MotionPlane(torch.tensor([0.0, 0.0, 1.0], dtype=F64), torch.zeros(3, dtype=F64))
    T, K = seq.n_frames, seq.n_links
    cont = labelled_contours(seq)
    first = len(rows)

    def add(section, method, metric, value):
        rows.append(dict(section=section, sequence=seq.name, tilt_deg=tilt, method=method, metric=metric,
                         value=float(value)))

    # (a) the whole bent object as one part (tapering and bending free in both paths)
    x, m = pad([p for p, _ in cont])
    true_bend = seq.joint_angles.sum(-1).abs() if K > 1 else torch.zeros(T, dtype=F64)
    t0 = time.time()
    r3 = fit_part_projected(x, cam, mask=m, plane=plane, fit_taper=True)
    t3 = time.time() - t0
    t0 = time.time()
    r2 = fit_part(x, mask=m)
    t2 = time.time() - t0
    for name, r, tt in (("projected3d", r3, t3), ("2d", r2, t2)):
        bend = r.params.bending_angle().abs()
        add("a_whole", name, "rms_px_median", r.rms.median())
        add("a_whole", name, "bend_err_deg_median", torch.rad2deg((bend - true_bend).abs()).median())
        add("a_whole", name, "seconds_per_frame", tt / T)

    # (a) per link: the pose estimates used for the joints
    est3, est2 = link_poses(seq, cont, plane)
    focal = float(torch.sqrt(cam.K[0, 0] * cam.K[1, 1]))
    for k in range(K):
        c_true = seq.link_centres[:, k]
        y_true = seq.link_rotations[:, k, :, 1]
        c_px = cam.project(c_true[:, None])[:, 0]
        u = cam.project((c_true + 1e-3 * y_true)[:, None])[:, 0] - c_px
        u = u / u.norm(dim=-1, keepdim=True)  # image direction of the true axis
        z_true = cam.to_camera(c_true[:, None])[:, 0, 2]
        width_true = 2 * seq.radii[k] * focal / z_true
        e3, e2 = est3[k], est2[k]
        c3 = cam.project(e3.c[:, None])[:, 0]
        v3 = cam.project((e3.c + 1e-3 * e3.R[:, :, 1])[:, None])[:, 0] - c3
        w3 = 2 * e3.radius * focal / cam.to_camera(e3.c[:, None])[:, 0, 2]
        c2, v2, w2 = e2.c, e2.R[:, :, 1], 2 * e2.radius
        sec = f"a_link{k + 1}"
        for name, e, cc, vv, ww in (("projected3d", e3, c3, v3, w3), ("2d", e2, c2, v2, w2)):
            d = cc - c_px
            along = (d * u).sum(-1)
            lateral = (d[:, 0] * u[:, 1] - d[:, 1] * u[:, 0]).abs()
            ang = torch.atan2(vv[:, 0] * u[:, 1] - vv[:, 1] * u[:, 0], (vv * u).sum(-1))
            add(sec, name, "rms_px_median", e.rms.median())
            add(sec, name, "lateral_err_px_median", lateral.median())
            add(sec, name, "along_offset_std_px", along.std())
            add(sec, name, "axis_err_deg_median", torch.rad2deg(angle_diff(ang, torch.zeros_like(ang))).median())
            add(sec, name, "width_err_px_median", (ww - width_true).abs().median())
            add(sec, name, "seconds_per_frame", e.seconds / T)
        add(sec, "projected3d", "radius_err_mm_median", (e3.radius - seq.radii[k]).abs().median())
        add(sec, "projected3d", "axis_err_3d_deg_median",
            torch.rad2deg(torch.arccos((e3.R[:, :, 1] * y_true).sum(-1).abs().clamp(max=1.0))).median())

    # (b) joints: solve_joint over the frames, 3D (then projected) and 2D (on the image)
    for j in range(K - 1):
        truth = seq.joints_px[:, j]
        a, b = est3[j], est3[j + 1]
        sol = solve_joint(a.R, a.c, b.R, b.c, ridge=1e-4)  # the ridge pins the hinge-axis direction
        px3 = cam.project(sol.points[None])[0]
        a2, b2 = est2[j], est2[j + 1]
        sol2 = solve_joint(a2.R, a2.c, b2.R, b2.c)
        for name, px, sl in (("projected3d", px3, sol), ("2d", sol2.points, sol2)):
            err = (px - truth).norm(dim=-1)
            add(f"b_joint{j + 1}", name, "joint_err_px_median", err.median())
            add(f"b_joint{j + 1}", name, "joint_err_px_max", err.max())
            add(f"b_joint{j + 1}", name, "score_residual", sl.residual)
        add(f"b_joint{j + 1}", "projected3d", "joint_err_mm_median",
            (sol.points - seq.joints[:, j]).norm(dim=-1).median())
    if verbose:
        _print(rows[first:])


def run_pipeline(seq: Sequence3D, rows: list[dict], *, verbose: bool = True) -> None:
    """(c) the planar 2D decomposition pipeline on the frames: part count and joint errors."""
    tilt = round(math.degrees(seq.tilt))
    first = len(rows)
    with tempfile.TemporaryDirectory() as d:
        res = run_sequence_2d(seq.frames.numpy(), d, masks=list(seq.labels.numpy() > 0))
        summary = res.summary
        with open(Path(d) / "joints.csv", newline="") as fh:
            jrows = list(csv.DictReader(fh))

    def add(metric, value):
        rows.append(dict(section="c_pipeline", sequence=seq.name, tilt_deg=tilt, method="2d_pipeline",
                         metric=metric, value=float(value)))

    add("true_parts", seq.n_links)
    add("parts", len(summary["parts"]))
    add("joints_found", len(summary["joints"]))
    by_joint: dict[int, list[tuple[int, float, float]]] = {}
    for r in jrows:
        by_joint.setdefault(int(r["joint"]), []).append((int(r["frame"]), float(r["x"]), float(r["y"])))
    used = set()
    for jid, pts in sorted(by_joint.items()):
        f = torch.tensor([p[0] for p in pts])
        xy = torch.tensor([[p[1], p[2]] for p in pts], dtype=F64)
        errs = [((xy - seq.joints_px[f, k]).norm(dim=-1), k) for k in range(seq.n_links - 1) if k not in used]
        if not errs:
            break
        e, k = min(errs, key=lambda ek: float(ek[0].mean()))
        used.add(k)
        add(f"joint{k + 1}_err_px_median", e.median())
    if verbose:
        _print(rows[first:])


def _joint_errors(seq: Sequence3D, jrows: list[dict]) -> dict[int, torch.Tensor]:
    """Per true joint (0-based): pixel errors of the found joint matched to it (greedy by
    mean error, one to one)."""
    by_joint: dict[int, list[tuple[int, float, float]]] = {}
    for r in jrows:
        by_joint.setdefault(int(r["joint"]), []).append((int(r["frame"]), float(r["x"]), float(r["y"])))
    cand = []
    for jid, pts in by_joint.items():
        f = torch.tensor([p[0] for p in pts])
        xy = torch.tensor([[p[1], p[2]] for p in pts], dtype=F64)
        for k in range(seq.n_links - 1):
            e = (xy - seq.joints_px[f, k]).norm(dim=-1)
            cand.append((float(e.mean()), jid, k, e))
    out: dict[int, torch.Tensor] = {}
    used = set()
    for _, jid, k, e in sorted(cand, key=lambda c: c[0]):
        if jid in used or k in out:
            continue
        used.add(jid)
        out[k] = e
    return out


def run_camera_pipeline(seq: Sequence3D, rows: list[dict], *, verbose: bool = True) -> None:
    """(d) the library's perspective path (:func:`torch_artseg.pipeline_camera.run_sequence_camera`,
    the user gives only K; the motion plane is estimated) next to the planar 2D pipeline, on the
    same rendered frames with the same silhouettes (the ground-truth masks ``labels > 0``; the
    segmentation into parts is the library's own): part count and joint errors."""
    from torch_artseg.geometry.projection import PerspectiveCamera
    from torch_artseg.pipeline_camera import run_sequence_camera

    tilt = round(math.degrees(seq.tilt))
    first = len(rows)
    frames, masks = seq.frames.numpy(), list(seq.labels.numpy() > 0)

    def add(method, metric, value):
        rows.append(dict(section="d_camera", sequence=seq.name, tilt_deg=tilt, method=method,
                         metric=metric, value=float(value)))

    for method in ("2d_pipeline", "camera_pipeline"):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.time()
            if method == "2d_pipeline":
                res = run_sequence_2d(frames, d, masks=masks)
                res2d_joints = list(res.summary["joints"])
            else:
                res = run_sequence_camera(frames, d, camera=PerspectiveCamera(seq.camera.K.clone()), masks=masks)
            secs = time.time() - t0
            with open(Path(d) / "joints.csv", newline="") as fh:
                jrows = list(csv.DictReader(fh))
        add(method, "true_parts", seq.n_links)
        add(method, "parts", len(res.summary["parts"]))
        add(method, "joints_found", len(res.summary["joints"]))
        for k, e in sorted(_joint_errors(seq, jrows).items()):
            add(method, f"joint{k + 1}_err_px_median", e.median())
            add(method, f"joint{k + 1}_err_px_max", e.max())
        if method == "camera_pipeline":
            add(method, "plane_tilt_deg", math.degrees(res.plane.tilt))
            add(method, "plane_estimated", float(res.plane.source == "estimated"))
            add(method, "joints_added_3d", len(res.summary["joints"]) - len(res2d_joints))
        add(method, "seconds", secs)
    if verbose:
        _print(rows[first:])


def _print(rows: list[dict]) -> None:
    for r in rows:
        print(f"{r['section']:10s} {r['sequence']:22s} {r['tilt_deg']:3d} {r['method']:12s} "
              f"{r['metric']:24s} {r['value']:9.3f}")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--pipeline-frames", type=int, default=40,
                    help="frames of the sequences given to the 2D pipeline (0: skip section c)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--camera-frames", type=int, default=40,
                    help="frames of the sequences given to the perspective library path (0: skip section d)")
    ap.add_argument("--only-camera", action="store_true", help="run section d only")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "out" / "perspective.csv")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if args.only_camera and args.out == Path(__file__).parent / "out" / "perspective.csv":
        args.out = Path(__file__).parent / "out" / "perspective_camera.csv"
    torch.set_num_threads(args.threads)
    rows: list[dict] = []
    for seed in args.seeds:
        for tilt in (0.0, 30.0):
            for make in (finger_3link_3d, lambda **kw: chain_3d(2, **kw)):
                if args.camera_frames:
                    seq = make(frames=args.camera_frames, tilt=math.radians(tilt), seed=seed)
                    run_camera_pipeline(dataclasses.replace(seq, name=f"{seq.name}_s{seed}"), rows)
                if args.only_camera:
                    continue
                seq = make(frames=args.frames, tilt=math.radians(tilt), seed=seed)
                seq = dataclasses.replace(seq, name=f"{seq.name}_s{seed}")
                run_sequence(seq, rows)
                if args.pipeline_frames:
                    seq = make(frames=args.pipeline_frames, tilt=math.radians(tilt), seed=seed)
                    run_pipeline(dataclasses.replace(seq, name=f"{seq.name}_s{seed}"), rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=["section", "sequence", "tilt_deg", "method", "metric", "value"])
        wr.writeheader()
        for r in rows:
            wr.writerow({**r, "value": f"{r['value']:.4f}"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
