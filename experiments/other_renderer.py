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
default all of :data:`STYLES`), ``--seeds`` the motion seeds.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decomposition import result_row, write_rows  # noqa: E402

from torch_artseg.data import random_chain  # noqa: E402
from torch_artseg.io import open_frames  # noqa: E402
from torch_artseg.pipeline import run_sequence  # noqa: E402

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


def render(seq, rng: np.random.Generator, style: dict) -> tuple[np.ndarray, np.ndarray]:
    """Frames ``(T, H, W, 3)`` uint8 RGB and labels ``(T, H, W)`` uint8 (0 background,
    ``k`` link k, the later link where two overlap) of ``seq``'s chain in ``style``."""
    T = seq.frames.shape[0]
    H, W = seq.frames.shape[1:3]
    V = seq.link_axes  # (T, K+1, 2): base end, joints, tip
    K = V.shape[1] - 1
    radii = seq.radii[:, 0]
    yy, xx = np.mgrid[0:H * SS, 0:W * SS] / SS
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
    frames, labels = [], []
    for t in range(T):
        lab = np.zeros((H * SS, W * SS), np.uint8)
        shade = np.zeros((H * SS, W * SS), np.float32)
        for k in range(K):
            a, b = V[t, k] * SS, V[t, k + 1] * SS
            r = radii[k] * SS
            m = np.zeros_like(lab)
            pa, pb = tuple(int(v) for v in np.round(a)), tuple(int(v) for v in np.round(b))
            cv2.line(m, pa, pb, 1, int(round(2 * r)), cv2.LINE_8)
            cv2.circle(m, pa, int(round(r)), 1, -1)
            cv2.circle(m, pb, int(round(r)), 1, -1)
            u = (b - a) / np.linalg.norm(b - a)
            n = np.array([-u[1], u[0]])
            s = np.clip(((xx * SS - a[0]) * n[0] + (yy * SS - a[1]) * n[1]) / r, -1, 1)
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
        small = cv2.resize(img.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
        small = small + rng.normal(0, style.get("noise", 4) / 255, small.shape)
        u8 = np.clip(small * 255 + 0.5, 0, 255).astype(np.uint8)
        if style.get("jpeg"):
            _, enc = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, style["jpeg"]])
            u8 = cv2.imdecode(enc, cv2.IMREAD_COLOR)[..., ::-1]
        frames.append(u8)
        labels.append(lab[SS // 2::SS, SS // 2::SS])  # the label at each pixel's centre
    return np.stack(frames), np.stack(labels)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="experiments/out/other_renderer")
    ap.add_argument("--styles", default=",".join(STYLES))
    ap.add_argument("--seeds", default="40,41,42,43")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    styles = args.styles.split(",")
    unknown = [s for s in styles if s not in STYLES]
    if unknown:
        ap.error(f"--styles: unknown {unknown}; expected some of {list(STYLES)}")
    torch.set_num_threads(args.threads)
    root = Path(args.out)
    rows = []
    for si, st in enumerate(STYLES):
        if st not in styles:
            continue
        for s in (int(x) for x in args.seeds.split(",")):
            for n_links in (2, 3):
                seq = random_chain(n_links, seed=s + 10 * n_links)
                frames, labels = render(seq, np.random.default_rng(1000 * si + s), STYLES[st])
                name = f"{st}_{n_links}_s{s}"
                fd = root / name / "frames"
                fd.mkdir(parents=True, exist_ok=True)
                for t, f in enumerate(frames):
                    cv2.imwrite(str(fd / f"{t:04d}.png"), f[..., ::-1])
                out = root / name / "result"
                res = run_sequence(open_frames(fd), out)
                row = result_row(name, seq, out, res, truth=labels)
                rows.append(row)
                print(", ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    path = Path("experiments/out/other_renderer.csv") if args.out == ap.get_default("out") \
        else root / "other_renderer.csv"
    write_rows(rows, path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
