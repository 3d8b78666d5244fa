"""Generalisation check on link sizes at the corners of the specified range.

The generators of :mod:`torch_artseg.data` draw link lengths of 50-100 px and radii of
7-15 px at random, so the corners of that range (short and wide, long and thin, a long
wide link next to a short thin one) are rare. This script draws 2- and 3-link chains
whose links all take such sizes (:data:`CONFIGS`; the 2-link chains take the first two
links), in the presets' motion (straight for 5-15 frames, then each joint bends once by
40-80 degrees, random signs, staggered onsets), each rendered by the project's renderer
(a random scene) and by the second renderer of ``other_renderer.py`` (a style cycling
with the seed and the link count), and measures them as ``decomposition.py`` does (part
count, joint errors, labels over the last quarter, split delays).

Writes ``experiments/out/sizes.csv``; ``--configs`` and ``--seeds`` choose the runs,
``--renderer own|other|both`` (default both).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from motions import chains_main, motion, place_and_render  # noqa: E402


#: Link sizes per configuration: (length, radius at the link's base, radius at its tip), px.
CONFIGS = {
    "short_wide": [(50, 15, 15)] * 3,
    "long_thin": [(100, 7, 7)] * 3,
    "short_thin": [(50, 7, 7)] * 3,
    "long_wide": [(95, 15, 15)] * 3,
    "longwide_shortthin": [(100, 15, 15), (50, 7, 7), (50, 7, 7)],
    "shortthin_longwide": [(50, 7, 7), (100, 15, 15), (90, 15, 15)],
    "taper": [(80, 15, 11), (65, 11, 8), (50, 8, 7)],
}
#: The second renderer's styles, cycled with ``seed + n_links``.
OTHER_STYLES = ("soft_shadow_jpeg", "grazing_shadow", "colour_specular", "grazing_texture_jpeg")


def make_sequence(config: str, n_links: int, seed: int):
    """A chain of ``n_links`` with ``config``'s link sizes in the presets' kind of motion,
    rendered by the project's renderer; None when no placement inside the image is found."""
    rng = np.random.default_rng(7000 + 10 * seed + n_links)
    spec = CONFIGS[config][:n_links]
    lengths = np.array([s[0] for s in spec], dtype=np.float64)
    radii = np.array([[s[1], s[2]] for s in spec], dtype=np.float64)
    for _ in range(2000):
        m = motion("monotonic", n_links - 1, rng)  # no family's change: the presets' bends
        seq = place_and_render(lengths, radii, m, rng, f"{config}_{n_links}link")
        if seq is not None:
            return seq
    return None


def main(argv=None) -> int:
    return chains_main(argv, description=__doc__.splitlines()[0], stem="sizes", flag="--configs",
                       names=CONFIGS, seeds="0,1,2", make=make_sequence,
                       style=lambda seed, n_links: OTHER_STYLES[(seed + n_links) % len(OTHER_STYLES)],
                       noise_seed=600)


if __name__ == "__main__":
    raise SystemExit(main())
