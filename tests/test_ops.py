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
