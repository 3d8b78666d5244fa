"""Tests for torch_artseg.geometry.rotations (2D angles, wxyz quaternions via kornia)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.autograd import gradcheck

from torch_artseg.geometry.rotations import (angle_to_matrix, matrix_to_angle, matrix_to_quaternion,
                                             normalize_quaternion, quaternion_to_matrix, wrap_angle)

DTYPES = [torch.float32, torch.float64]
F64 = torch.float64


def _random_quats(n: int, seed: int) -> np.ndarray:
    """wxyz, not normalised, with a few near-half-turn (w ~ 0) and near-identity entries."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q[0] = [1e-9, 0.3, -0.8, 0.5]   # half turn
    q[1] = [1.0, 1e-8, 0.0, -1e-8]  # identity
    q[2] = [-0.2, 0.1, 0.9, -0.3]   # negative w
    return q * rng.uniform(0.3, 3.0, size=(n, 1))


@pytest.mark.parametrize("dtype", DTYPES)
def test_angle_matrix_round_trip(dtype):
    a = torch.linspace(-3 * math.pi, 3 * math.pi, 37, dtype=dtype).reshape(37, 1).expand(37, 2)
    R = angle_to_matrix(a)
    assert R.shape == (37, 2, 2, 2) and R.dtype == dtype
    an = a.double().numpy()
    ref = np.stack([np.stack([np.cos(an), -np.sin(an)], -1), np.stack([np.sin(an), np.cos(an)], -1)], -2)
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    np.testing.assert_allclose(R.double().numpy(), ref, atol=tol)
    eye = torch.eye(2, dtype=dtype).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye)
    back = matrix_to_angle(R)
    assert back.shape == a.shape and back.dtype == dtype
    assert bool((back > -math.pi - 1e-6).all()) and bool((back <= math.pi + 1e-6).all())
    # same rotation: the difference is a multiple of 2 pi
    k = (back.double() - a.double()) / (2 * math.pi)
    np.testing.assert_allclose(k.numpy(), np.round(k.numpy()), atol=1e-6)
    # rotating +pi/2 maps x to y (counter-clockwise in a right-handed frame)
    torch.testing.assert_close(angle_to_matrix(torch.tensor(math.pi / 2, dtype=dtype)) @ torch.tensor(
        [1.0, 0.0], dtype=dtype), torch.tensor([0.0, 1.0], dtype=dtype), rtol=0, atol=1e-6)


def test_wrap_angle():
    a = torch.tensor([-7.0, -math.pi, -1.0, 0.0, 2.0, math.pi, 9.5, 100.0], dtype=F64)
    w = wrap_angle(a)
    assert bool((w >= -math.pi).all()) and bool((w < math.pi).all())
    k = (a - w) / (2 * math.pi)
    torch.testing.assert_close(k, torch.round(k), rtol=0, atol=1e-12)
    assert float(wrap_angle(torch.tensor(math.pi, dtype=F64))) == pytest.approx(-math.pi)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_to_matrix_matches_scipy(dtype):
    q = _random_quats(20, 0)
    R = quaternion_to_matrix(torch.tensor(q, dtype=dtype))
    assert R.shape == (20, 3, 3) and R.dtype == dtype
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy is xyzw
    np.testing.assert_allclose(R.double().numpy(), ref, atol=2e-6 if dtype == torch.float32 else 1e-12)
    # batched shapes
    R2 = quaternion_to_matrix(torch.tensor(q, dtype=dtype).reshape(4, 5, 4))
    torch.testing.assert_close(R2.reshape(20, 3, 3), R)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_matrix_round_trip(dtype):
    q = torch.tensor(_random_quats(30, 1), dtype=dtype)
    qn = normalize_quaternion(q)
    R = quaternion_to_matrix(q)
    back = matrix_to_quaternion(R)
    assert back.shape == q.shape and back.dtype == dtype
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    # q and -q are the same rotation; near a half turn (w ~ 0) either sign may come back
    err = torch.minimum((back - qn).norm(dim=-1), (back + qn).norm(dim=-1))
    assert float(err.max()) < tol
    torch.testing.assert_close(quaternion_to_matrix(back), R, rtol=0, atol=tol)
    # matrix -> quaternion -> matrix from scipy's random rotations
    Rs = torch.tensor(Rotation.random(25, random_state=2).as_matrix(), dtype=dtype)
    torch.testing.assert_close(quaternion_to_matrix(matrix_to_quaternion(Rs)), Rs, rtol=0, atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_normalize_quaternion(dtype):
    q = torch.tensor(_random_quats(12, 3), dtype=dtype).reshape(3, 4, 4)
    n = normalize_quaternion(q)
    assert n.shape == q.shape and n.dtype == dtype
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(3, 4, dtype=dtype))
    assert bool((n[..., 0] >= 0).all())
    # parallel (or antiparallel) to the input, and the same rotation
    cos = (n * q).sum(-1) / q.norm(dim=-1)
    torch.testing.assert_close(cos.abs(), torch.ones_like(cos))
    torch.testing.assert_close(quaternion_to_matrix(n), quaternion_to_matrix(q))
    # idempotent, and a zero quaternion gives no NaN
    torch.testing.assert_close(normalize_quaternion(n), n)
    assert bool(torch.isfinite(normalize_quaternion(torch.zeros(4, dtype=dtype))).all())


def test_rotation_gradcheck():
    a = torch.tensor([-2.0, 0.1, 3.0], dtype=F64, requires_grad=True)
    assert gradcheck(angle_to_matrix, (a,), eps=1e-6, atol=1e-8)
    q = torch.tensor(_random_quats(4, 4)[1:], dtype=F64, requires_grad=True)
    assert gradcheck(quaternion_to_matrix, (q,), eps=1e-6, atol=1e-7)
    assert gradcheck(normalize_quaternion, (q,), eps=1e-6, atol=1e-7)


def test_errors():
    with pytest.raises(TypeError):
        angle_to_matrix(torch.tensor([1, 2]))
    with pytest.raises(ValueError, match="R"):
        matrix_to_angle(torch.zeros(3, 3))
    with pytest.raises(ValueError, match="q"):
        quaternion_to_matrix(torch.zeros(2, 3))
    with pytest.raises(TypeError, match="q"):
        quaternion_to_matrix(torch.zeros(2, 4, dtype=torch.int64))
    with pytest.raises(ValueError, match="R"):
        matrix_to_quaternion(torch.zeros(2, 2, 2))
    with pytest.raises(ValueError, match="q"):
        normalize_quaternion(torch.zeros(3))
    with pytest.raises(TypeError, match="q"):
        normalize_quaternion(torch.zeros(4, dtype=torch.int64))
    with pytest.raises(TypeError, match="R"):
        matrix_to_angle(torch.eye(2, dtype=torch.int64))
    with pytest.raises(TypeError, match="R"):
        matrix_to_quaternion(torch.eye(3, dtype=torch.int64))
