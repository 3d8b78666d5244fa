"""Generalisation check on frames drawn by a second, independent renderer.

The project's own sequences come from :mod:`torch_artseg.data`; the method is meant for
images made by other software. This script draws the same kind of chains with OpenCV
primitives instead, in a different style: 4x supersampled round-capped links (later links
drawn over earlier ones), a Lambert-like cylinder shading with its own light model, a
background of a gradient plus low-frequency blotches (optionally fine texture), optional
soft cast shadows, specular highlights and JPEG compression. The motion (link lengths,
radii, joint angles) is that of :func:`torch_artseg.data.random_chain` for seeds never
used while developing. Each run goes through the whole pipeline and is measured as in
``decomposition.py`` (part count, joint error, label accuracy over the last quarter,
split delays).

Writes ``experiments/out/other_renderer.csv``. ``--styles`` picks styles (comma-separated,
default all of :data:`STYLES`), ``--seeds`` the motion seeds. ``--border F`` crops each
sequence so that its base link runs out of the image (as ``decomposition.py --border``);
``--image-border keep`` fits the outline along the image border as the object's.
``--occluder late|mid`` draws an occluder over each sequence and, side by side, runs the
same frames without it (``--no-clear`` skips that run): the ``clear_*`` columns hold its
part count, joint errors and its labels' accuracy on the occluded run's frames and visible
object pixels, the measure to hold ``label_acc_occluded_frames`` against when the occluder
passes before every part is found; ``*_found`` and ``*_both``: both runs' labels over the
occluded frames in which the clear run (``found``) or both runs (``both``) have all their
parts, as in ``occlusion.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decomposition import _read_png_labels, label_accuracy, result_row, write_rows  # noqa: E402
from occlusion import _part_counts  # noqa: E402

from torch_artseg.data import cut_at_base, random_chain  # noqa: E402
from torch_artseg.io import open_frames  # noqa: E402
from torch_artseg.pipeline import run_sequence, write_synthetic_frames  # noqa: E402

#: Render styles. elev: light elevation above the image plane; ambient / floor: the
#: shading's ambient term and lower bound; shadow: cast-shadow offset (px) and blur;
#: texture: fine background texture; colour: saturated object colours; specular: highlights;
#: noise: sensor noise (grey levels); jpeg: JPEG quality.
STYLES = {
    "soft": dict(elev=math.radians(60), ambient=0.3, floor=0.3),
    "soft_shadow_jpeg": dict(elev=math.radians(60), ambient=0.3, floor=0.3, shadow=(5, 4), shadow_blur=1.5,
                             jpeg=85),
    "grazing": dict(),
    "grazing_texture_jpeg": dict(texture=True, jpeg=80),
    "grazing_shadow": dict(shadow=(6, 5), shadow_blur=1.5),
    "colour_specular": dict(colour=True, specular=True, noise=6),
}

SS = 4  # supersampling factor


def occluder_path(seq, rng: np.random.Generator, when: str) -> dict:
    """An occluder of this renderer's own kind for ``seq``: a shaded ellipse (semi-axes
    10-22 by 22-45 px) of one of four saturated colours (green, yellow, purple, cyan; not
    chosen against the object's or the background's colour), crossing a random link's
    middle at the middle of its 10-25 frames, on a straight path across that link.
    ``when``: ``"late"`` puts it after every joint has bent past 15 degrees (the paper's
    Fig. 6), ``"mid"`` in the middle of the sequence (during the bends)."""
    T = seq.frames.shape[0]
    n = int(rng.integers(10, 26))
    if when == "late":
        bent = seq.bend_frame()
        past = int(np.where(bent < 0, 0, bent).max())
        start = int(np.clip(rng.integers(past + 1, max(past + 2, T - n)), 0, T - n))
    elif when == "mid":
        start = int(np.clip(T // 2 - n // 2 + rng.integers(-5, 6), 0, T - n))
    else:
        raise ValueError(f"when: expected 'late' or 'mid', got {when!r}")
    t_mid = start + n // 2
    V = seq.link_axes[t_mid]
    k = int(rng.integers(0, V.shape[0] - 1))
    centre = V[k] + rng.uniform(0.3, 0.7) * (V[k + 1] - V[k])
    u = (V[k + 1] - V[k]) / np.linalg.norm(V[k + 1] - V[k])
    across = np.array([-u[1], u[0]]) * rng.choice([-1.0, 1.0])
    ang = rng.uniform(-0.6, 0.6)
    d = np.array([math.cos(ang) * across[0] - math.sin(ang) * across[1],
                  math.sin(ang) * across[0] + math.cos(ang) * across[1]])
    travel = rng.uniform(80.0, 140.0)
    hue = rng.choice([(0.15, 0.75, 0.25), (0.85, 0.75, 0.1), (0.7, 0.2, 0.8), (0.1, 0.7, 0.7)])
    return dict(start=start, end=start + n, p0=centre - 0.5 * travel * d, p1=centre + 0.5 * travel * d,
                axes=(rng.uniform(10.0, 22.0), rng.uniform(22.0, 45.0)), angle=rng.uniform(0, math.pi),
                rgb=np.array(hue))


def render(seq, rng: np.random.Generator, style: dict, occluder: dict | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames ``(T, H, W, 3)`` uint8 RGB, labels ``(T, H, W)`` uint8 (0 background or
    hidden, ``k`` link k, the later link where two overlap) and the occluder's mask
    ``(T, H, W)`` bool of ``seq``'s chain in ``style``, with ``occluder``
    (:func:`occluder_path`) drawn over it (casting its own shadow in a shadow style)."""
    T = seq.frames.shape[0]
    H, W = seq.frames.shape[1:3]
    V = seq.link_axes  # (T, K+1, 2): base end, joints, tip
    K = V.shape[1] - 1
    radii = seq.radii[:, 0]
    # supersample (i, j) lies at ((j + 0.5) / SS - 0.5, (i + 0.5) / SS - 0.5) in image
    # coordinates (pixel centres at integers): each pixel's SS x SS block averages around
    # its centre, as the ground truth's coordinates mean (until session 36 the grid was
    # j / SS, which shifted the frames by (SS - 1) / (2 SS) = 0.375 px in x and y)
    iy, ix = np.mgrid[0:H * SS, 0:W * SS].astype(np.float64)
    xx, yy = (ix + 0.5) / SS - 0.5, (iy + 0.5) / SS - 0.5
    # background: a gradient in a random direction, low-frequency blotches, optional texture
    ang = rng.uniform(0, 2 * math.pi)
    base = rng.uniform(0.25, 0.8)
    grad = base + 0.15 * ((xx - W / 2) * math.cos(ang) + (yy - H / 2) * math.sin(ang)) / W
    blotches = cv2.resize(rng.normal(0, 1, (6, 8)).astype(np.float32), (W * SS, H * SS),
                          interpolation=cv2.INTER_CUBIC)
    bg = (grad + 0.05 * blotches)[..., None] * np.array(rng.uniform(0.6, 1.0, 3))
    if style.get("texture"):
        tex = cv2.resize(rng.normal(0, 1, (H // 2, W // 2)).astype(np.float32), (W * SS, H * SS),
                         interpolation=cv2.INTER_LINEAR)
        bg = bg + 0.03 * tex[..., None]
    # object: darker than a bright background, brighter than a dark one
    obj = np.array(rng.uniform(0.05, 0.3, 3)) if base > 0.5 else np.array(rng.uniform(0.6, 0.95, 3))
    if style.get("colour"):
        obj = np.array([0.8, 0.3, 0.2]) if rng.uniform() < 0.5 else np.array([0.2, 0.5, 0.8])
    light = np.array([math.cos(rng.uniform(0, 2 * math.pi)), math.sin(rng.uniform(0, 2 * math.pi))])
    elev, amb = style.get("elev", math.radians(31)), style.get("ambient", 0.35)
    frames, labels, occ_masks = [], [], []
    for t in range(T):
        lab = np.zeros((H * SS, W * SS), np.uint8)
        shade = np.zeros((H * SS, W * SS), np.float32)
        for k in range(K):
            a, b = (V[t, k] + 0.5) * SS - 0.5, (V[t, k + 1] + 0.5) * SS - 0.5  # supersample indices
            r = radii[k] * SS
            m = np.zeros_like(lab)
            # end points and cap radii to 1/8 of a supersample (OpenCV's fixed-point shift)
            pa, pb = tuple(int(v) for v in np.round(a * 8)), tuple(int(v) for v in np.round(b * 8))
            cv2.line(m, pa, pb, 1, int(round(2 * r)), cv2.LINE_8, 3)
            cv2.circle(m, pa, int(round(r * 8)), 1, -1, cv2.LINE_8, 3)
            cv2.circle(m, pb, int(round(r * 8)), 1, -1, cv2.LINE_8, 3)
            u = (b - a) / np.linalg.norm(b - a)
            n = np.array([-u[1], u[0]])
            s = np.clip(((ix - a[0]) * n[0] + (iy - a[1]) * n[1]) / r, -1, 1)
            lam = amb + (1 - amb) * (s * math.cos(elev) * float(n @ light)
                                     + np.sqrt(1 - s * s) * math.sin(elev) * 1.17)
            lam = np.clip(lam, style.get("floor", 0.15), 1.2)
            sel = m > 0
            lab[sel] = k + 1
            shade[sel] = lam[sel]
        img = bg.copy()
        if style.get("shadow"):
            off = np.array(style["shadow"]) * SS
            M = np.float32([[1, 0, off[0]], [0, 1, off[1]]])
            sh = cv2.warpAffine((lab > 0).astype(np.float32), M, (W * SS, H * SS))
            sh = cv2.GaussianBlur(sh, (0, 0), style.get("shadow_blur", 1.0) * SS)
            img = img * (1 - 0.45 * sh[..., None])
        sel = lab > 0
        img[sel] = shade[sel][:, None] * obj
        if style.get("specular"):
            img[sel] += (np.clip(shade[sel] - 0.9, 0, None) * 3)[:, None]
        om = np.zeros((H * SS, W * SS), bool)
        if occluder is not None and occluder["start"] <= t < occluder["end"]:
            f = (t - occluder["start"]) / max(occluder["end"] - occluder["start"] - 1, 1)
            c = (1 - f) * occluder["p0"] + f * occluder["p1"]
            ca, sa = math.cos(occluder["angle"]), math.sin(occluder["angle"])
            ea, eb = occluder["axes"]
            ex = ((xx - c[0]) * ca + (yy - c[1]) * sa) / ea
            ey = (-(xx - c[0]) * sa + (yy - c[1]) * ca) / eb
            rr = ex * ex + ey * ey
            om = rr <= 1.0
            if style.get("shadow"):  # its shadow falls on the object and the background
                sh = cv2.warpAffine(om.astype(np.float32), M, (W * SS, H * SS))
                sh = cv2.GaussianBlur(sh, (0, 0), style.get("shadow_blur", 1.0) * SS)
                img = img * (1 - 0.45 * sh[..., None])
            nz = np.sqrt(np.clip(1 - rr, 0, 1))  # ellipsoid normal's z, then in-plane parts
            lam_o = amb + (1 - amb) * np.clip(nz * math.sin(elev) + (ex * light[0] + ey * light[1]) * 0.5
                                              * math.cos(elev), 0, None)
            img[om] = lam_o[om][:, None] * occluder["rgb"]
            lab[om] = 0
        small = cv2.resize(img.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
        small = small + rng.normal(0, style.get("noise", 4) / 255, small.shape)
        u8 = np.clip(small * 255 + 0.5, 0, 255).astype(np.uint8)
        if style.get("jpeg"):
            _, enc = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, style["jpeg"]])
            u8 = cv2.imdecode(enc, cv2.IMREAD_COLOR)[..., ::-1]
        frames.append(u8)
        labels.append(lab[SS // 2::SS, SS // 2::SS])  # the label within 1 / (2 SS) px of each pixel's centre
        occ_masks.append(om[SS // 2::SS, SS // 2::SS])
    return np.stack(frames), np.stack(labels), np.stack(occ_masks)


def choices(ap: argparse.ArgumentParser, flag: str, value: str, known) -> list[str]:
    """The comma-separated ``value`` of ``flag`` as a list, each one of ``known`` (else
    ``ap.error``)."""
    picked = value.split(",")
    unknown = [v for v in picked if v not in known]
    if unknown:
        ap.error(f"{flag}: unknown {unknown}; expected some of {list(known)}")
    return picked


def run_frames(name: str, seq, frames: np.ndarray, root: Path, truth: np.ndarray | None, *,
               image_border: str = "cut") -> tuple[dict, Path]:
    """Write ``frames`` (``(T, H, W, 3)`` uint8 RGB) as ``root/name/frames/NNNN.png``, run
    the whole pipeline into ``root/name/result`` (``image_border``: of
    :func:`~torch_artseg.pipeline.run_sequence`) and measure it against ``seq``'s ground
    truth (``truth``: the labels drawn with the frames, None: ``seq.labels``); returns the
    metrics row and the results folder."""
    fd = root / name / "frames"
    write_synthetic_frames(frames, fd)
    out = root / name / "result"
    res = run_sequence(open_frames(fd), out, image_border=image_border)
    return result_row(name, seq, out, res, truth=truth), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="experiments/out/other_renderer")
    ap.add_argument("--styles", default=",".join(STYLES))
    ap.add_argument("--seeds", default="40,41,42,43")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--occluder", choices=("late", "mid"), default=None,
                    help="draw an occluder of this renderer's kind crossing the chain after the bends "
                         "('late', as in the paper's Fig. 6) or during them ('mid'); the CSV then also has "
                         "the label accuracy on the occluded frames (visible object pixels) and the "
                         "fraction of occluder pixels labelled as a part")
    ap.add_argument("--no-clear", action="store_true",
                    help="with --occluder: do not also run each sequence without its occluder (the CSV's "
                         "clear_* columns: that run's part count, joint errors and labels on the occluded "
                         "run's frames and visible object pixels)")
    ap.add_argument("--border", type=float, default=None, metavar="F",
                    help="crop each sequence so that its base link runs out of the image at F of its length "
                         "(the crop of torch_artseg.data.cut_at_base; the CSV stem gets _bF)")
    ap.add_argument("--image-border", choices=("cut", "keep"), default="cut",
                    help="run_sequence(image_border=...) (keep: the stem gets _keep)")
    args = ap.parse_args(argv)
    if args.border is not None and not 0 < args.border < 1:
        ap.error("--border: expected a fraction in (0, 1)")
    styles = choices(ap, "--styles", args.styles, STYLES)
    torch.set_num_threads(args.threads)
    root = Path(args.out)
    rows = []
    for si, st in enumerate(STYLES):
        if st not in styles:
            continue
        for s in (int(x) for x in args.seeds.split(",")):
            for n_links in (2, 3):
                seq = random_chain(n_links, seed=s + 10 * n_links)
                occ = None if args.occluder is None else \
                    occluder_path(seq, np.random.default_rng(77000 + 1000 * si + 10 * s + n_links), args.occluder)
                frames, labels, occ_mask = render(seq, np.random.default_rng(1000 * si + s), STYLES[st], occ)
                # the same frames without the occluder (same object, background and noise: the
                # occluder draws no random numbers)
                clear = render(seq, np.random.default_rng(1000 * si + s), STYLES[st], None)[:2] \
                    if occ is not None and not args.no_clear else None
                if args.border is not None:
                    # this renderer's frames and truth, cropped with the chain's coordinates
                    whole = seq
                    seq = cut_at_base(dataclasses.replace(whole, frames=frames, labels=labels, occluder=occ_mask),
                                      args.border)
                    frames, labels, occ_mask = seq.frames, seq.labels, seq.occluder
                    if clear is not None:
                        c = cut_at_base(dataclasses.replace(whole, frames=clear[0], labels=clear[1]), args.border)
                        clear = (c.frames, c.labels)
                name = f"{st}_{n_links}_s{s}"
                row, out = run_frames(name, seq, frames, root, labels, image_border=args.image_border)
                if occ is not None:
                    pred = _read_png_labels(out / "labels", labels.shape[0])
                    on = occ_mask.reshape(len(occ_mask), -1).any(-1)
                    row["occluded_frames"] = f"{occ['start']}-{occ['end'] - 1}"
                    row["label_acc_occluded_frames"] = round(label_accuracy(labels[on], pred[on]), 4)
                    row["occluder_labelled"] = round(float((pred[occ_mask] != 0).mean()), 4)
                if clear is not None:
                    crow, cout = run_frames(f"{name}_clear", seq, clear[0], root, clear[1],
                                            image_border=args.image_border)
                    T = labels.shape[0]
                    cpred = _read_png_labels(cout / "labels", T)
                    row["clear_parts"] = crow["parts"]
                    row["clear_joint_err_median_px"] = crow["joint_err_median_px"]
                    # the clear run's labels on the occluded run's frames and visible object pixels
                    row["clear_label_acc_occluded_frames"] = round(label_accuracy(labels[on], cpred[on]), 4)
                    # as occlusion.py: the occluded frames in which the clear run has all its
                    # parts (a part cannot be labelled before its split), and in which both have
                    found = _part_counts(cout, T) == seq.n_links
                    both = found & (_part_counts(out, T) == seq.n_links)
                    for key, sel in (("found", on & found), ("both", on & both)):
                        row[f"occluded_frames_{key}"] = int(sel.sum())
                        for prefix, p in (("", pred), ("clear_", cpred)):
                            row[f"{prefix}label_acc_occluded_{key}"] = \
                                round(label_accuracy(labels[sel], p[sel]), 4) if sel.any() else float("nan")
                rows.append(row)
                print(", ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    stem = "other_renderer" if args.occluder is None else f"other_renderer_occluder_{args.occluder}"
    if args.border is not None:
        stem += f"_b{args.border:g}"
    if args.image_border != "cut":
        stem += f"_{args.image_border}"
    path = Path(f"experiments/out/{stem}.csv") if args.out == ap.get_default("out") else root / f"{stem}.csv"
    write_rows(rows, path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
