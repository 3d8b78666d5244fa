"""The paper's occluded-arm experiment, synthetic: an object of another colour and
shape crosses in front of 2- and 3-link chains for 10-25 frames.

Each sequence is run twice, without and with the occluder (same chain, same
motion, same seed), and the metrics are written side by side:
parts at the end, median joint error over all frames once established
(occluded ones included), label accuracy on the *visible* object pixels over
the last quarter and over the occluded frames (for the clear run: the same frames
and the pixels visible in the occluded run, like for like), the same over those
occluded frames in which the clear run already has all its parts (a part cannot be
labelled before its split: on a 3-link chain occluded while it first bends, most
occluded frames come before the splits, with or without the occluder), the same over
the occluded frames in which both runs have all their parts (a split waits for its kink
to be seen: a joint hidden by the occluder splits after it), and the fraction of
occluder pixels labelled as a part. Writes ``experiments/out/occlusion.csv`` (with
``--out DIR``: ``DIR/occlusion.csv``).

``--variants`` adds re-renderings of some sequences (same chain, motion and occluder
path) that the generator does not draw: an occluder whose colour is close to the
object's (``close``: a third of the way from the object's albedo to the occluder's
drawn one), a lighter (``light``) and a darker (``dark``) background.

``--late`` adds the paper's own case (seed Fig. 6: the occluder passes once the parts
have been found): each 3-link chain re-rendered with its occluder (same shape, colour,
size, duration, and crossing the same point of the same link at the same angle to it)
moved to the end of the sequence, after every joint has bent by more than 15 degrees.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decomposition import _read_png_labels, joint_errors, label_accuracy, rerender, write_rows  # noqa: E402

import dataclasses  # noqa: E402

from torch_artseg.data import random_chain, robot_arm_2link  # noqa: E402
from torch_artseg.io import open_frames  # noqa: E402
from torch_artseg.pipeline import run_sequence, write_synthetic_frames  # noqa: E402


def _part_counts(out: Path, T: int) -> np.ndarray:
    """``(T,)`` number of live parts per frame, from ``parts.csv``."""
    counts = np.zeros(T, dtype=int)
    for r in csv.DictReader(open(out / "parts.csv")):
        counts[int(r["frame"])] += 1
    return counts


def _run(seq, root: Path, *, like=None, found=None):
    """Metrics of one run, the frames ``(T,)`` in which it has all its true parts, and a
    function giving, for some frames ``(T,)`` bool, how many of them are occluded and the
    run's label accuracy on those.

    ``like``: the occluded version of a clear ``seq``: its label accuracy on the
    occluded frames is then measured on the same frames and the same (visible there)
    pixels, for a like-for-like comparison. ``found``: ``(T,)`` bool, the frames in which
    the clear run has all its parts (default: this run's own)."""
    write_synthetic_frames(seq, root / "frames")
    res = run_sequence(open_frames(root / "frames"), root / "result")
    out = root / "result"
    summary = json.loads((out / "summary.json").read_text())
    T = seq.frames.shape[0]
    labels = _read_png_labels(out / "labels", T)
    q = slice(T - T // 4, T)
    ref = seq if like is None else like
    has_all = _part_counts(out, T) == seq.joints.shape[1] + 1
    found = has_all if found is None else found
    occluded = ref.occluder.reshape(T, -1).any(-1)

    def acc(frames):
        truth = np.where(ref.labels[frames] > 0, seq.labels[frames], 0)
        return round(label_accuracy(truth, labels[frames]), 4) if len(frames) else float("nan")

    occ_px = seq.occluder & (seq.labels_full == 0) | (seq.occluder & (seq.labels == 0))
    leak = float((labels[occ_px] != 0).mean()) if occ_px.any() else float("nan")
    return dict(parts=len(summary["parts"]), joint_err_median_px=";".join(f"{e:.2f}" for e in joint_errors(seq, out)),
                label_acc_last_quarter=round(label_accuracy(seq.labels[q], labels[q]), 4),
                label_acc_occluded_frames=acc(np.nonzero(occluded)[0]),
                occluded_frames_found=int((occluded & found).sum()),
                label_acc_occluded_found=acc(np.nonzero(occluded & found)[0]),
                occluder_labelled=round(leak, 4), fps=round(res.frames_per_second, 2)), has_all, \
        lambda frames: (int((occluded & frames).sum()), acc(np.nonzero(occluded & frames)[0]))


def _pair(row: dict, clear_seq, occ_seq, root: Path) -> dict:
    """Run the clear and the occluded sequence and add both runs' metrics to ``row``."""
    m_clear, found, acc_clear = _run(clear_seq, root / f"{row['sequence']}_clear", like=occ_seq)
    m_occ, has_all, acc_occ = _run(occ_seq, root / f"{row['sequence']}_occ", found=found)
    both = found & has_all
    for m, acc in ((m_clear, acc_clear), (m_occ, acc_occ)):
        m["occluded_frames_both"], m["label_acc_occluded_both"] = acc(both)
    row.update({f"{k}_clear": v for k, v in m_clear.items()})
    row.update({f"{k}_occ": v for k, v in m_occ.items()})
    print(", ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    return row


def variant(seq, kind: str, *, seed: int = 0):
    """Re-render a chain sequence with a close-coloured occluder or another background."""
    info = seq.info
    occs = info["occluders"]
    bg = info["background"]
    obj = np.asarray(info["object_rgb"], dtype=np.float64).reshape(-1, 3)[0]
    if kind == "close":
        occs = tuple(dataclasses.replace(o, rgb=tuple(float(v) for v in np.clip(obj + (np.asarray(o.rgb) - obj) / 3, 0, 1)))
                     for o in occs)
    elif kind in ("light", "dark"):
        f = 1.6 if kind == "light" else 0.45
        bg = dataclasses.replace(bg, rgb=tuple(float(v) for v in np.clip(np.asarray(bg.rgb) * f + (0.15 if kind == "light" else 0.0), 0, 1)))
    else:
        raise ValueError(f"kind: expected 'close', 'light' or 'dark', got {kind!r}")
    return rerender(seq, background=bg, occluder=occs if len(occs) else None, seed=seed, name=f"{seq.name}_{kind}")


def late(seq, *, seed: int = 0):
    """``(clear, occluded)``: ``seq`` re-rendered without and with its occluder moved to the
    last frames of the sequence, the occluder crossing the same point of the same link at
    the same angle to it (its own motion relative to the link kept)."""
    (occ,) = seq.info["occluders"]
    axes = seq.link_axes
    T, n = seq.frames.shape[0], occ.end_frame - occ.start_frame
    start = T - 1 - n
    # the bends must be past 15 degrees when the occluder comes (it comes after the splits)
    bent = seq.bend_frame()  # (-1: never)
    past = int(np.where(bent < 0, T, bent).max())
    if start < past:
        raise ValueError(f"{seq.name}: the occluder's {n} frames do not fit after the last bend "
                         f"passes 15 degrees (frame {past} of {T})")
    t_old = (occ.start_frame + occ.end_frame - 1) // 2
    mid = 0.5 * (np.asarray(occ.start_xy) + np.asarray(occ.end_xy))
    a, b = axes[t_old, :-1], axes[t_old, 1:]
    ab = b - a
    f = np.clip(((mid - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    k = int(np.argmin(np.linalg.norm(a + f[:, None] * ab - mid, axis=-1)))
    half = 0.5 * (np.asarray(occ.end_xy) - np.asarray(occ.start_xy))
    t_new = (start + start + n - 1) // 2
    a2, b2 = axes[t_new, k], axes[t_new, k + 1]
    turn = np.arctan2(*(b2 - a2)[::-1]) - np.arctan2(*ab[k][::-1])
    c, s = np.cos(turn), np.sin(turn)
    half2 = np.array([c * half[0] - s * half[1], s * half[0] + c * half[1]])
    target = a2 + f[k] * (b2 - a2)
    moved = dataclasses.replace(occ, start_frame=start, end_frame=start + n,
                                start_xy=tuple(float(v) for v in target - half2),
                                end_xy=tuple(float(v) for v in target + half2), angle=float(occ.angle + turn))
    name = f"{seq.name}_late"
    return rerender(seq, occluder=None, seed=seed, name=name), rerender(seq, occluder=moved, seed=seed, name=name)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="experiments/out/occlusion")
    ap.add_argument("--variants", action="store_true", help="also run the close-colour / light / dark variants")
    ap.add_argument("--late", action="store_true",
                    help="also run the 3-link chains with the occluder passing after the splits")
    ap.add_argument("--arm-seeds", default="0,1", help="seeds of the 2-link arms (default 0,1)")
    ap.add_argument("--chain3-seeds", default="10,11", help="seeds of the 3-link chains (default 10,11)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    arm = lambda s, o: robot_arm_2link(seed=s, occluder=o)  # noqa: E731
    chain3 = lambda s, o: random_chain(3, seed=s, occluder=o)  # noqa: E731
    cases = [("arm", arm, [int(x) for x in args.arm_seeds.split(",") if x]),
             ("chain3", chain3, [int(x) for x in args.chain3_seeds.split(",") if x])]
    root = Path(args.out)
    rows = []
    for name, make, seeds in cases:
        for s in (seeds[:1] if args.quick else seeds):
            rows.append(_pair(dict(sequence=f"{name}_s{s}"), make(s, False), make(s, True), root))
    if args.late:
        for s in (cases[1][2][:1] if args.quick else cases[1][2]):
            clear_seq, occ_seq = late(chain3(s, True))
            rows.append(_pair(dict(sequence=f"chain3_s{s}_late"), clear_seq, occ_seq, root))
    if args.variants:
        for name, make, s, kind in [("chain3", chain3, 10, "close"), ("arm", arm, 0, "close"),
                                    ("chain3", chain3, 11, "light"), ("arm", arm, 1, "dark")]:
            base = make(s, True)
            occ_seq = variant(base, kind)
            base.info["occluders"] = ()  # the same scene without its occluder
            rows.append(_pair(dict(sequence=f"{name}_s{s}_{kind}"), variant(base, kind), occ_seq, root))
    # like decomposition.py: the default folder's table is experiments/out/occlusion.csv,
    # another --out folder gets its own (a trial run does not overwrite the reference table)
    path = Path("experiments/out/occlusion.csv") if args.out == ap.get_default("out") else Path(args.out) / "occlusion.csv"
    write_rows(rows, path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
