"""Reproduce the paper's finger / robot-arm experiments on synthetic sequences.

For each sequence (2-link arms, 3-link fingers, random 2- and 3-link chains of
varied lengths, widths, colours and lighting, and elastic rods as the negative
control) this runs the whole pipeline (:func:`torch_artseg.pipeline.run_sequence`,
frames -> silhouettes -> contours -> tracker -> results folder) and measures,
against the ground truth:

- parts: number of parts alive at the end (truth: the number of links);
- joint_err_median_px: median distance of each established joint to its true
  joint over the frames it is reported (joints matched by mean distance);
- label_acc_last_quarter: fraction of true object pixels whose label is the
  right part over the last quarter of the frames (found parts matched to true
  links by largest overlap, one to one);
- label_spill_last_quarter: background pixels labelled as a part over the last
  quarter, as a fraction of the true object pixels (what the accuracy cannot see);
- split_delay: for each true joint, frame of the split that created it minus
  the frame its angle reached 15 degrees (the target is <= 8);
- fps: frames per second of the whole run (I/O included).

Writes ``experiments/out/decomposition.csv`` and prints a table. ``--quick``
runs a small subset; ``--heldout`` runs seeds never used while developing the tracker
(``experiments/out/decomposition_heldout.csv``); ``--boxes`` runs arms of rectangular links,
a shape family the tracker was not developed on (``experiments/out/decomposition_boxes.csv``);
``--widths`` runs 3-link chains whose links differ strongly in width (thin next to wide,
``experiments/out/decomposition_widths.csv``); ``--four`` runs 4-link chains
(``experiments/out/decomposition_four.csv``);
``--scale K`` renders the chains K times larger (joint errors stay in the larger image's pixels);
``--noise S`` renders with sensor noise of S grey levels (default 4). ``--border F`` crops each
sequence so that its base link runs out of the image at F of its length
(:func:`torch_artseg.data.cut_at_base`, e.g. an arm whose shoulder is out of view); with
``--image-border keep`` the outline along the image border is fitted as the object's. Figures like the paper's Fig. 5 are the overlay images
in each run's folder.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from torch_artseg.data import box_arm, cut_at_base, elastic_rod, finger_3link, random_chain, render_chain, robot_arm_2link
from torch_artseg.io import open_frames
from torch_artseg.pipeline import run_sequence, write_synthetic_frames


def _read_png_labels(folder: Path, n: int) -> np.ndarray:
    import cv2  # experiments may use OpenCV directly

    return np.stack([cv2.imread(str(folder / f"{t:04d}.png"), cv2.IMREAD_UNCHANGED) for t in range(n)])


def label_accuracy(true: np.ndarray, found: np.ndarray) -> float:
    """Accuracy over true object pixels after matching found ids to true ids by overlap."""
    tids = [t for t in np.unique(true) if t != 0]
    fids = [f for f in np.unique(found) if f != 0]
    pairs = sorted(((int(((true == t) & (found == f)).sum()), t, f) for t in tids for f in fids), reverse=True)
    used_t, used_f, mapping = set(), set(), {}
    for n, t, f in pairs:
        if t in used_t or f in used_f or n == 0:
            continue
        mapping[f] = t
        used_t.add(t)
        used_f.add(f)
    mapped = np.zeros_like(found)
    for f, t in mapping.items():
        mapped[found == f] = t
    obj = true != 0
    return float((mapped[obj] == true[obj]).mean()) if obj.any() else float("nan")


def label_spill(true: np.ndarray, found: np.ndarray) -> float:
    """Background pixels labelled as a part, as a fraction of the true object pixels."""
    obj = int((true != 0).sum())
    return float(((true == 0) & (found != 0)).sum()) / obj if obj else float("nan")


def joint_errors(seq, out: Path) -> list[float]:
    rows = list(csv.DictReader(open(out / "joints.csv")))
    if not rows or seq.joints.shape[1] == 0:
        return []
    by_joint: dict[int, list[tuple[int, float, float]]] = {}
    for r in rows:
        by_joint.setdefault(int(r["joint"]), []).append((int(r["frame"]), float(r["x"]), float(r["y"])))
    meds, used_found, used_true = [], set(), set()
    cands = []
    for jid, pts in by_joint.items():
        f = np.array([p[0] for p in pts])
        xy = np.array([[p[1], p[2]] for p in pts])
        for k in range(seq.joints.shape[1]):
            d = np.linalg.norm(xy - seq.joints[f, k], axis=-1)
            cands.append((float(d.mean()), jid, k, float(np.median(d))))
    for mean, jid, k, med in sorted(cands):
        if jid in used_found or k in used_true:
            continue
        used_found.add(jid)
        used_true.add(k)
        meds.append(med)
    return meds


def split_delays(seq, summary: dict) -> list[int]:
    bends = seq.bend_frame(math.radians(15.0)) if seq.joints.shape[1] else []
    splits = sorted(s["frame"] for s in summary["splits"])
    return [int(s - b) for s, b in zip(splits, sorted(int(b) for b in bends))]


def sequences(quick: bool, noise: float = 4.0 / 255.0):
    seeds = [0, 1] if quick else [0, 1, 2, 3]
    for s in seeds:
        yield f"arm_s{s}", robot_arm_2link(seed=s, noise_sigma=noise)
        yield f"finger_s{s}", finger_3link(seed=s, noise_sigma=noise)
    for s in ([10] if quick else [10, 11, 12]):
        yield f"chain2_s{s}", random_chain(2, seed=s, noise_sigma=noise)
        yield f"chain3_s{s}", random_chain(3, seed=s, noise_sigma=noise)
    for s in ([0] if quick else [0, 1]):
        yield f"rod_s{s}", elastic_rod(seed=s, noise_sigma=noise)


def heldout_sequences(noise: float = 4.0 / 255.0):
    """Seeds never looked at while the tracker was developed (a generalisation check)."""
    for s in (4, 5):
        yield f"arm_s{s}", robot_arm_2link(seed=s, noise_sigma=noise)
    for s in (4, 5, 6):
        yield f"finger_s{s}", finger_3link(seed=s, noise_sigma=noise)
    for s in (13, 14):
        yield f"chain2_s{s}", random_chain(2, seed=s, noise_sigma=noise)
    for s in (13, 14, 15):
        yield f"chain3_s{s}", random_chain(3, seed=s, noise_sigma=noise)
    for s in (2, 3, 4, 5):
        yield f"rod_s{s}", elastic_rod(seed=s, noise_sigma=noise)


def box_sequences(noise: float = 4.0 / 255.0):
    """Another shape family, never used while developing: robot arms of rectangular,
    bevelled links with rounded corners (:func:`torch_artseg.data.box_arm`)."""
    for s in (0, 1, 2, 3):
        yield f"box2_s{s}", box_arm(2, seed=s, noise_sigma=noise)
    for s in (0, 1, 2):
        yield f"box3_s{s}", box_arm(3, seed=s, noise_sigma=noise)


def four_link_sequences(noise: float = 4.0 / 255.0):
    """4-link random chains (lengths 50-100 px, radii 7-15 px, 320x240), seeds 0-11: each
    part born of a split is monitored again, so the chain is found one split at a time
    (three splits). None of them was used while developing the tracker."""
    for s in range(12):
        yield f"chain4_s{s}", random_chain(4, seed=s, noise_sigma=noise)


#: Width patterns of :func:`width_sequences` (thin, mid, wide: radii 7.5, 11, 14.5 px).
WIDTH_PATTERNS = {"twt": (7.5, 14.5, 7.5), "wtw": (14.5, 7.5, 14.5), "up": (7.5, 11.0, 14.5),
                  "down": (14.5, 11.0, 7.5), "tww": (7.5, 14.5, 14.5), "wwt": (14.5, 14.5, 7.5)}


def width_sequences(noise: float = 4.0 / 255.0):
    """3-link chains whose links differ strongly in width (thin 7.5 px, wide 14.5 px
    radius, the ends of the specified range): random chains of seeds never used while
    developing, re-rendered with each pattern of :data:`WIDTH_PATTERNS` (a generalisation
    check of the width steps between links)."""
    for k, (pattern, radii) in enumerate(WIDTH_PATTERNS.items()):
        seq = random_chain(3, seed=30 + k, noise_sigma=noise)
        r = np.repeat(np.asarray(radii, dtype=np.float64)[:, None], 2, axis=1)
        yield f"width_{pattern}_s{30 + k}", rerender(seq, radii=r, name=f"width_{pattern}")


def rerender(seq, *, seed: int = 1, name: str | None = None, **changes):
    """A chain sequence rendered again from its own geometry, motion and scene
    (``render_chain``), with ``changes`` to its arguments (e.g. ``background``,
    ``occluder``); the noise is drawn anew from ``seed``."""
    inf = seq.info
    kw = dict(lengths=seq.lengths, radii=seq.radii, joint_angles=seq.joint_angles,
              base_xy=inf["base_xy"], base_angle=inf["base_angle"], image_size=seq.image_size,
              object_rgb=inf["object_rgb"], background=inf["background"], lighting=inf["lighting"],
              shadow=inf["shadow"], noise_sigma=inf["noise_sigma"], blur_sigma=inf["blur_sigma"],
              gain_jitter=inf["gain_jitter"], occluder=inf["occluders"] or None,
              link_shape=inf.get("link_shape", "capsule"),
              **{key: inf[key] for key in ("corner", "bevel", "hub") if key in inf})
    kw.update(changes)
    return render_chain(seed=seed, name=seq.name if name is None else name, **kw)


def scaled(seq, k: float):
    """The same chain sequence rendered ``k`` times larger (image, links, shadow, blur; the
    motion and the scene as they were): the method's thresholds are relative to the parts'
    size, so its results should not change but for the pixel unit."""
    inf = seq.info
    sh = inf["shadow"]
    if sh is not None:
        sh = dataclasses.replace(sh, offset=(sh.offset[0] * k, sh.offset[1] * k), blur_sigma=sh.blur_sigma * k)
    H, W = seq.frames.shape[1:3]
    return rerender(seq, lengths=seq.lengths * k, radii=seq.radii * k, base_xy=np.asarray(inf["base_xy"]) * k,
                    image_size=(int(round(W * k)), int(round(H * k))), shadow=sh, blur_sigma=inf["blur_sigma"] * k)


def result_row(name: str, seq, out: Path, res, truth: np.ndarray | None = None) -> dict:
    """The metrics of one run (results folder ``out``, :func:`run_sequence`'s ``res``)
    against ``seq``'s ground truth; ``truth``: true labels ``(T, H, W)`` instead of
    ``seq.labels`` (frames drawn by another renderer)."""
    summary = json.loads((out / "summary.json").read_text())
    truth = seq.labels if truth is None else truth
    T = truth.shape[0]
    labels = _read_png_labels(out / "labels", T)
    q = slice(T - T // 4, T)
    return dict(sequence=name, true_parts=seq.n_links, parts=len(summary["parts"]),
                joints_found=len(summary["joints"]),
                joint_err_median_px=";".join(f"{e:.2f}" for e in joint_errors(seq, out)),
                label_acc_last_quarter=round(label_accuracy(truth[q], labels[q]), 4),
                label_spill_last_quarter=round(label_spill(truth[q], labels[q]), 4),
                split_delay=";".join(str(d) for d in split_delays(seq, summary)),
                fps=round(res.frames_per_second, 2))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="experiments/out/decomposition")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--heldout", action="store_true",
                    help="run the held-out seeds instead (writes experiments/out/decomposition_heldout.csv)")
    ap.add_argument("--boxes", action="store_true",
                    help="run the rectangular-link arms instead (writes experiments/out/decomposition_boxes.csv)")
    ap.add_argument("--four", action="store_true",
                    help="run 4-link chains instead (writes experiments/out/decomposition_four.csv)")
    ap.add_argument("--widths", action="store_true",
                    help="run 3-link chains of strongly unequal link widths instead "
                         "(writes experiments/out/decomposition_widths.csv)")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="render the chains this many times larger (rods are left out; the CSV stem gets _xK)")
    ap.add_argument("--noise", type=float, default=4.0,
                    help="sensor noise std in grey levels of 255 (default 4; the CSV stem gets _nS otherwise)")
    ap.add_argument("--border", type=float, default=None, metavar="F",
                    help="crop each sequence so that its base link runs out of the image at F of its length "
                         "(torch_artseg.data.cut_at_base; the CSV stem gets _bF)")
    ap.add_argument("--image-border", choices=("cut", "keep"), default="cut",
                    help="run_sequence(image_border=...): the outline along the image border exerts no force "
                         "on parts of known length (cut, default) or is fitted as outline (keep; stem gets _keep)")
    args = ap.parse_args(argv)
    if args.border is not None and not 0 < args.border < 1:
        ap.error("--border: expected a fraction in (0, 1)")
    if not args.noise >= 0:
        ap.error("--noise: expected a std >= 0")
    if not args.scale > 0:
        ap.error("--scale: expected a factor > 0")
    torch.set_num_threads(args.threads)
    root = Path(args.out)
    rows = []
    noise = args.noise / 255.0
    # the first of these flags given picks the set and its CSV stem
    sets = {"boxes": box_sequences, "widths": width_sequences, "four": four_link_sequences,
            "heldout": heldout_sequences}
    flag = next((f for f in sets if getattr(args, f)), None)
    seqs = sets[flag](noise) if flag else sequences(args.quick, noise)
    stem = f"decomposition_{flag}" if flag else "decomposition"
    for name, seq in seqs:
        if args.scale != 1.0:
            if name.startswith("rod"):
                continue
            seq = scaled(seq, args.scale)
        if args.border is not None:
            seq = cut_at_base(seq, args.border)
        run_dir = root / name
        frames_dir = run_dir / "frames"
        write_synthetic_frames(seq, frames_dir)
        res = run_sequence(open_frames(frames_dir), run_dir / "result", image_border=args.image_border)
        row = result_row(name, seq, run_dir / "result", res)
        rows.append(row)
        print(", ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    if args.scale != 1.0:
        stem += f"_x{args.scale:g}"
    if args.noise != 4.0:
        stem += f"_n{args.noise:g}"
    if args.border is not None:
        stem += f"_b{args.border:g}"
    if args.image_border != "cut":
        stem += f"_{args.image_border}"
    path = Path(f"experiments/out/{stem}.csv") if args.out == ap.get_default("out") else root / f"{stem}.csv"
    write_rows(rows, path)
    return 0


def write_rows(rows: list[dict], path: Path) -> None:
    """Write result rows (dicts with the same keys) to a CSV file and say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
