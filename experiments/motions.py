"""Generalisation check on motions the generators of :mod:`torch_artseg.data` never make.

The presets' chains start straight, then every joint bends once, monotonically, by
40-80 degrees over half the sequence or more, while the base drifts by at most 8 px and
8 degrees. Image sequences from elsewhere move otherwise. This script draws 2- and 3-link
chains (lengths 50-100 px, radii 7-15 px, straight for the first 5-15 frames) in these
motion families:

- ``swing``: the whole chain turns about its base end by 30-70 degrees over the
  sequence (a shoulder), from the first frame on, while the joints bend as usual;
- ``drift``: the base travels 50-90 px across the image and turns by 10-25 degrees;
- ``wave``: each joint flexes to 50-85 degrees, then extends back to 40-60 % of that;
- ``together``: every joint starts bending at the same frame, at the same pace;
- ``small``: bends of only 22-32 degrees (just past the 15 degrees of the split delay);
- ``fast``: each bend takes only 6-10 frames (up to about 13 degrees a frame);
- ``late``: the bends start at frame 28-35 and take 10-15 frames;
- ``bent``: the chain does not start straight: each joint is bent by 25-45 degrees from
  the first frame, then bends further, the same way, by 30-50 degrees from frame 5-24 on
  (its ``split_delay`` counts from frame 0, where every joint is already past 15 degrees).

Each chain is rendered twice: by the project's renderer (:func:`torch_artseg.data.render_chain`,
a random scene) and by the second renderer of ``other_renderer.py`` (style ``soft_shadow_jpeg``
or ``grazing``, alternating with the seed), and measured as in ``decomposition.py``.

Writes ``experiments/out/motions.csv``; ``--families`` and ``--seeds`` choose the runs,
``--renderer own|other|both`` (default both).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decomposition import write_rows  # noqa: E402
from other_renderer import STYLES, choices, render, run_frames  # noqa: E402

from torch_artseg.data import chain_vertices, render_chain  # noqa: E402
from torch_artseg.data.synthetic import _place, _ramp, _random_scene, _segments_clear  # noqa: E402

FAMILIES = ("swing", "drift", "wave", "together", "small", "fast", "late", "bent")
T = 60
MARGIN = 10.0


def motion(family: str, n_joints: int, rng: np.random.Generator) -> dict:
    """Joint angles ``(T, n_joints)``, base shift ``(T, 2)`` and base rotation ``(T,)`` of
    ``family``'s motion; a name not in :data:`FAMILIES` (e.g. ``"monotonic"``) gives the
    presets' motion (straight for 5-15 frames, then each joint bends once by 40-80 degrees)."""
    s = int(rng.integers(5, 16))
    q = np.zeros((T, n_joints))
    shift = np.zeros((T, 2))
    rot = np.zeros(T)
    sign0 = rng.choice([-1.0, 1.0])
    same = rng.uniform() < 0.5

    def sign():
        return sign0 if same else rng.choice([-1.0, 1.0])

    if family == "late":
        s = int(rng.integers(28, 36))
    if family == "bent":
        for j in range(n_joints):
            sg = rng.choice([-1.0, 1.0])
            q0 = sg * math.radians(rng.uniform(25.0, 45.0))
            onset = s + int(rng.integers(0, 10))
            dur = rng.uniform(0.5, 0.85) * (T - 1 - onset)
            q[:, j] = q0 + sg * math.radians(rng.uniform(30.0, 50.0)) * _ramp(T, onset, dur)
        return dict(q=q, shift=shift, rot=rot, straight=0)
    dur_0 = 0.0  # the first joint's duration ("together": every joint's)
    for j in range(n_joints):
        rest = T - 1 - s
        onset = s + (0 if j == 0 or family == "together" else int(rng.integers(0, int(0.3 * rest) + 1)))
        dur = rng.uniform(0.5, 0.85) * max(2.0, T - 1 - onset)
        amp = math.radians(rng.uniform(40.0, 80.0))
        if family == "together":
            dur = rng.uniform(0.5, 0.85) * rest if j == 0 else dur_0
        if family == "small":
            amp = math.radians(rng.uniform(22.0, 32.0))
        elif family == "fast":
            dur = rng.uniform(6.0, 10.0)
        elif family == "late":
            dur = rng.uniform(10.0, 15.0)
        if j == 0:
            dur_0 = dur
        a = sign() * amp
        if family == "wave":
            a = sign() * math.radians(rng.uniform(50.0, 85.0))
            up = rng.uniform(0.3, 0.45) * (T - 1 - onset)
            back = rng.uniform(0.4, 0.6)
            q[:, j] = a * (_ramp(T, onset, up) - (1 - back) * _ramp(T, onset + up, 0.9 * (T - 1 - onset - up)))
        else:
            q[:, j] = a * _ramp(T, onset, dur)
    q[:s] = 0.0
    whole = _ramp(T, 0, T - 1)
    if family == "swing":
        rot = rng.choice([-1.0, 1.0]) * math.radians(rng.uniform(30.0, 70.0)) * whole
    elif family == "drift":
        ang = rng.uniform(0, 2 * math.pi)
        shift = whole[:, None] * rng.uniform(50.0, 90.0) * np.array([math.cos(ang), math.sin(ang)])[None, :]
        rot = rng.choice([-1.0, 1.0]) * math.radians(rng.uniform(10.0, 25.0)) * whole
    return dict(q=q, shift=shift, rot=rot, straight=s)


def make_sequence(family: str, n_links: int, seed: int):
    """A chain of ``n_links`` in ``family``'s motion, rendered by the project's renderer
    (a :class:`~torch_artseg.data.SyntheticSequence` with its ground truth)."""
    rng = np.random.default_rng(9000 + 100 * FAMILIES.index(family) + 10 * seed + n_links)
    for _ in range(500):
        lengths = rng.uniform(50.0, 100.0, size=n_links)
        radii = np.repeat(rng.uniform(7.0, 15.0, size=(n_links, 1)), 2, axis=1)
        seq = place_and_render(lengths, radii, motion(family, n_links - 1, rng), rng, f"{family}_{n_links}link")
        if seq is not None:
            return seq
    raise RuntimeError(f"{family}: no placement found for seed {seed}")


def place_and_render(lengths: np.ndarray, radii: np.ndarray, m: dict, rng: np.random.Generator, name: str):
    """The chain ``lengths (K,)``, ``radii (K, 2)`` in motion ``m`` (of :func:`motion`) at a
    random heading and place inside a 320x240 image, rendered by the project's renderer in a
    random scene; None when its links touch or no place fits it."""
    W, H = 320, 240
    theta0 = rng.uniform(0, 2 * math.pi)
    local = chain_vertices(lengths, m["q"], m["shift"], theta0 + m["rot"])
    if not _segments_clear(local, radii):
        return None
    vr = np.maximum(np.concatenate([radii[:, 0], [0.0]]), np.concatenate([[0.0], radii[:, 1]]))
    off = _place(local, vr, W, H, rng, MARGIN)
    if off is None:
        return None
    scene = _random_scene(rng)
    seq = render_chain(lengths=lengths, radii=radii, joint_angles=m["q"], base_xy=m["shift"] + off,
                       base_angle=theta0 + m["rot"], image_size=(W, H), object_rgb=scene["object_rgb"],
                       background=scene["background"], lighting=scene["lighting"], shadow=scene["shadow"],
                       blur_sigma=scene["blur_sigma"], gain_jitter=scene["gain_jitter"], seed=rng, name=name)
    seq.info.update(straight_frames=m["straight"])
    return seq


def run_chains(names, seeds, make, style, *, renderer: str, root: Path, noise_seed: int) -> list[dict]:
    """Run the pipeline on each chain ``make(name, n_links, seed)`` (2 and 3 links, for
    each name and seed; None: skipped, with a line saying so) as drawn by the project's
    renderer (``renderer`` "own" or "both") and by the second one (``"other"`` or
    ``"both"``) in style ``style(seed, n_links)``, its noise drawn from ``noise_seed +
    seed``; prints and returns the metrics rows (``run_frames``)."""
    rows = []
    for name in names:
        for s in seeds:
            for n_links in (2, 3):
                seq = make(name, n_links, s)
                if seq is None:
                    print(f"{name}_{n_links}_s{s}: no placement inside the image, skipped", flush=True)
                    continue
                runs = []
                if renderer in ("own", "both"):
                    runs.append(("own", seq.frames, None))
                if renderer in ("other", "both"):
                    tag = style(s, n_links)
                    frames, labels, _ = render(seq, np.random.default_rng(noise_seed + s), STYLES[tag])
                    runs.append((tag, frames, labels))
                for tag, frames, labels in runs:
                    row, _ = run_frames(f"{name}_{n_links}_s{s}_{tag}", seq, frames, root, labels)
                    rows.append(row)
                    print(", ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    return rows


def chains_main(argv, *, description: str, stem: str, flag: str, names, seeds: str, make, style,
                noise_seed: int) -> int:
    """The command line of a script that runs chains through :func:`run_chains`: ``--out``
    (default ``experiments/out/<stem>``), ``flag`` (which of ``names``, comma-separated,
    default all), ``--seeds`` (default ``seeds``), ``--renderer``, ``--threads``; writes the
    rows to ``experiments/out/<stem>.csv`` (``<out>/<stem>.csv`` for another ``--out``)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", default=f"experiments/out/{stem}")
    ap.add_argument(flag, default=",".join(names))
    ap.add_argument("--seeds", default=seeds)
    ap.add_argument("--renderer", choices=("own", "other", "both"), default="both")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    picked = choices(ap, flag, getattr(args, flag.lstrip("-")), names)
    torch.set_num_threads(args.threads)
    root = Path(args.out)
    rows = run_chains(picked, [int(x) for x in args.seeds.split(",")], make, style,
                      renderer=args.renderer, root=root, noise_seed=noise_seed)
    path = Path(f"experiments/out/{stem}.csv") if args.out == ap.get_default("out") else root / f"{stem}.csv"
    write_rows(rows, path)
    return 0


def main(argv=None) -> int:
    return chains_main(argv, description=__doc__.splitlines()[0], stem="motions", flag="--families",
                       names=FAMILIES, seeds="0,1", make=make_sequence,
                       style=lambda seed, n_links: "soft_shadow_jpeg" if seed % 2 == 0 else "grazing",
                       noise_seed=500)


if __name__ == "__main__":
    raise SystemExit(main())
