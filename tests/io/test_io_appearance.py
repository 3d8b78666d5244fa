import numpy as np
import pytest

from torch_artseg.io.appearance import ColourModel
from torch_artseg.io.silhouette import largest_component


def test_colour_model_removes_an_occluder_of_another_colour():
    rng = np.random.default_rng(0)
    frame = np.zeros((50, 80, 3), np.uint8)
    obj = np.zeros((50, 80), bool)
    obj[10:40, 5:60] = True
    occ = np.zeros((50, 80), bool)
    occ[5:45, 50:75] = True
    shade = np.linspace(60, 120, 55)[None, :, None]  # shading along the object
    frame[10:40, 5:60] = np.clip(shade + rng.normal(0, 4, (30, 55, 3)), 0, 255).astype(np.uint8)
    cm = ColourModel()
    assert not cm.ready
    assert (cm.object_mask(frame, obj) == obj).all()  # unchanged until learnt
    cm.update(frame, obj)
    frame[occ] = (40, 200, 60)
    kept = cm.object_mask(frame, obj | occ)
    assert kept[occ].mean() < 0.01
    assert kept[obj & ~occ].mean() > 0.99


def test_colour_model_rejects_bad_rate():
    with pytest.raises(ValueError):
        ColourModel(rate=0.0)


def test_largest_component_opens_thin_rims():
    m = np.zeros((40, 40), bool)
    m[5:30, 5:30] = True
    m[35, 0:40] = True  # a 1-pixel rim, removed by the opening
    m[0:3, 35:38] = True  # a small separate blob
    out = largest_component(m)
    assert out.dtype == bool
    assert out[10, 10] and not out[35, 20] and not out[1, 36]
    assert not largest_component(np.zeros((5, 5), bool)).any()
