"""Tests of the small vector helpers against the generic torch reductions."""

from __future__ import annotations

import pytest
import torch

from torch_artseg._ops import dot, rotate, sqnorm


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_match_torch_reductions(d, dtype):
    g = torch.Generator().manual_seed(d)
    a = torch.randn(4, 7, d, generator=g, dtype=dtype)
    b = torch.randn(4, 7, d, generator=g, dtype=dtype)
    R = torch.randn(4, d, d, generator=g, dtype=dtype)
    torch.testing.assert_close(dot(a, b), (a * b).sum(-1))
    torch.testing.assert_close(sqnorm(a), a.square().sum(-1))
    torch.testing.assert_close(rotate(R, a), a @ R.transpose(-1, -2))
    assert dot(a, b).dtype == dtype


def test_gradcheck():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(2, 5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, 5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    R = torch.randn(2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(dot, (a, b))
    assert torch.autograd.gradcheck(rotate, (R, a))


@pytest.mark.parametrize("shapes", [((3, 1), (1, 4)), ((), (2, 3)), ((5, 1, 2), (4, 1)), ((2,), (2,), (1,)), ()])
def test_broadcast_shapes_matches_torch(shapes):
    from torch_artseg._checks import broadcast_shapes
    assert broadcast_shapes(*shapes) == torch.broadcast_shapes(*shapes)


def test_broadcast_shapes_rejects_like_torch():
    from torch_artseg._checks import broadcast_shapes
    with pytest.raises(RuntimeError):
        torch.broadcast_shapes((3,), (4,))
    with pytest.raises(RuntimeError):
        broadcast_shapes((3,), (4,))
