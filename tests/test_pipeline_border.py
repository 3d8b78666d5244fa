"""A chain that runs out of the image: the outline along the image border is not its end."""

import numpy as np
import pytest
import torch

from torch_artseg.data import cut_at_base, finger_3link
from torch_artseg.pipeline import compare_to_ground_truth, run_sequence


@pytest.fixture(scope="module")
def finger_out_of_view():
    # a finger whose base link is cut by the bottom of the image (30 % of it out of view
    # in every frame); its tip link also leaves the picture in the last 15 frames
    return cut_at_base(finger_3link(seed=1), 0.3)


def _errors(seq, out):
    cmp = compare_to_ground_truth(seq, out)
    return cmp.found_parts, sorted(m.mean_error for m in cmp.joints if m.true_joint is not None)


def test_the_image_border_does_not_pull_a_part_of_known_length(finger_out_of_view, tmp_path):
    seq = finger_out_of_view
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run_sequence(seq.frames, tmp_path / "cut")
        run_sequence(seq.frames, tmp_path / "keep", image_border="keep")
    finally:
        torch.set_num_threads(n)
    parts, cut = _errors(seq, tmp_path / "cut")
    assert parts == 3 and len(cut) == 2
    assert max(cut) < 2.5, cut
    # fitted as outline, the border pushes the tip link back into the picture once it
    # leaves it (its length is held): that joint ends up many pixels off
    _, keep = _errors(seq, tmp_path / "keep")
    assert np.nanmax(keep) > 2.0 * max(cut), (keep, cut)
