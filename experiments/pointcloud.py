"""Active part decomposition on 3D point-cloud sequences (issue 6).

For several seeds of 3-link chains (non-parallel hinge axes), 2-link chains and elastic
rods (the negative control), all sampled as surface point clouds of 2000 points per
frame with noise 1 % of the object's size (:mod:`torch_artseg.data.synthetic3d`), this
writes each sequence as a folder of ``.npy`` frames, runs the whole 3D pipeline on that
folder (:func:`torch_artseg.io.pointclouds.open_point_clouds` ->
:func:`torch_artseg.pipeline3d.run_point_cloud_sequence`, i.e. what ``artseg fit
FOLDER`` does) and measures against the ground truth:

- parts: parts alive at the end (truth: the number of links);
- joints_found: established joints matched to true joints;
- joint_err_median: per true joint, the median over the frames it is reported of the
  distance to the true joint, in units and in % of the object's size (joints joined by
  ``;``); joint_err_max_pct: the largest of those;
- joint_err_last_pct: the same at the last frame;
- label_acc: fraction of points labelled with the right part (found parts matched to
  true links one to one) over the frames from the last split on; label_acc_last: at the
  last frame;
- split_frames / bend_frames: frames of the splits and the frames at which each true
  joint's angle reached 15 degrees;
- seconds: wall time of the run (I/O included).

Writes ``experiments/out/pointcloud.csv`` (and the runs under
``experiments/out/pointcloud/``) and prints a table. ``--quick`` runs one seed of each.
``--seeds`` picks the seeds (default 0-3, those used while developing; 4-7 were held
out): a 3-link and a 2-link chain for each, a rod for the first two; other seeds write
``pointcloud_s4_5_6_7.csv`` etc.
``--view`` samples one-sided (view-dependent) scans instead of whole surfaces.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torch_artseg.data.synthetic3d import chain_2link_cloud, chain_3link_cloud, elastic_rod_cloud
from torch_artseg.io.pointclouds import open_point_clouds, write_point_cloud_frames
from torch_artseg.pipeline3d import compare_point_cloud_to_ground_truth, run_point_cloud_sequence

OUT = Path(__file__).resolve().parent / "out"

COLUMNS = ["sequence", "true_parts", "parts", "true_joints", "joints_found", "joint_err_median",
           "joint_err_median_pct", "joint_err_max_pct", "joint_err_last_pct", "label_acc", "label_acc_last",
           "split_frames", "bend_frames", "size", "seconds"]


def run_one(name: str, seq, root: Path) -> dict:
    frames = root / name / "frames"
    result = root / name / "result"
    if frames.is_dir():
        for p in frames.glob("*.npy"):
            p.unlink()
    write_point_cloud_frames(seq, frames)
    t0 = time.perf_counter()
    run_point_cloud_sequence(open_point_clouds(frames), result)
    seconds = time.perf_counter() - t0
    cmp = compare_point_cloud_to_ground_truth(seq, result)
    matched = sorted((m for m in cmp.joints if m.true_joint is not None), key=lambda m: m.true_joint)
    med = [m.median_error for m in matched]
    last = [m.last_error for m in matched]
    if seq.joint_angles.shape[1]:
        over = np.abs(seq.joint_angles) >= math.radians(15.0)
        bend = [int(np.argmax(over[:, k])) if over[:, k].any() else -1 for k in range(over.shape[1])]
    else:
        bend = []

    def pct(v: float) -> str:
        return f"{100.0 * v / cmp.size:.2f}"

    return {
        "sequence": name, "true_parts": cmp.true_parts, "parts": cmp.found_parts, "true_joints": cmp.true_joints,
        "joints_found": len(matched),
        "joint_err_median": ";".join(f"{v:.4f}" for v in med),
        "joint_err_median_pct": ";".join(pct(v) for v in med),
        "joint_err_max_pct": pct(max(med)) if med else "",
        "joint_err_last_pct": ";".join(pct(v) for v in last),
        "label_acc": f"{cmp.label_accuracy:.4f}", "label_acc_last": f"{cmp.label_accuracy_last:.4f}",
        "split_frames": ";".join(str(s) for s in cmp.split_frames),
        "bend_frames": ";".join(str(b) for b in bend),
        "size": f"{cmp.size:.3f}", "seconds": f"{seconds:.1f}",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one seed of each kind")
    ap.add_argument("--view", action="store_true", help="one-sided (view-dependent) scans")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--seeds", default="0,1,2,3",
                    help="comma-separated seeds (default 0-3, the development seeds; 4-7 were held out)")
    args = ap.parse_args(argv)
    try:
        seeds = [int(x) for x in args.seeds.split(",")]
    except ValueError:
        ap.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    torch.set_num_threads(1)
    if args.quick:
        seeds = seeds[:1]
    view = (0.3, -0.2, 1.0) if args.view else None
    tag = "pointcloud_view" if args.view else "pointcloud"
    if args.seeds != "0,1,2,3":
        tag += "_s" + "_".join(str(s) for s in seeds)
    root = OUT / tag
    root.mkdir(parents=True, exist_ok=True)
    kw = dict(frames=args.frames, n_points=args.points, noise=0.01, view=view)
    jobs = []
    for s in seeds:
        jobs.append((f"chain3_s{s}", chain_3link_cloud(seed=s, **kw)))
        jobs.append((f"chain2_s{s}", chain_2link_cloud(seed=100 + s, **kw)))
        if s in seeds[:2]:
            jobs.append((f"rod_s{s}", elastic_rod_cloud(seed=200 + s, **kw)))
    rows = []
    for name, seq in jobs:
        row = run_one(name, seq, root)
        rows.append(row)
        print(" ".join(f"{k}={row[k]}" for k in ("sequence", "true_parts", "parts", "joint_err_median_pct",
                                                  "label_acc", "split_frames", "bend_frames", "seconds")),
              flush=True)
    path = OUT / f"{tag}.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
