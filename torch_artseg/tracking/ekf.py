"""Extended Kalman filter in torch, batched over any leading dimensions.

The seed (§3.3) tracks each part with an extended Kalman filter whose state is the
model parameters and their rates; the prediction defines the search region in which
contour data are accepted (see :mod:`torch_artseg.tracking.gating`) and a part whose
contour is missing coasts on the prediction (``z=None``, or an all-``False`` mask).

Conventions
-----------
- A state is a :class:`GaussianState` ``(x, P)``: mean ``x (..., n)`` and covariance
  ``P (..., n, n)``. All leading dimensions are batch dimensions (e.g. one item per
  part); the operands of one call broadcast against each other.
- Transition ``f`` and measurement ``h`` are callables on *batched* tensors,
  ``f: (..., n) -> (..., n)`` and ``h: (..., n) -> (..., m)``, acting independently on
  each batch item (output item ``b`` depends only on input item ``b``). They may close
  over per-item tensors of the same batch shape (e.g. each part's correspondences).
  When their Jacobian is not given it is computed by forward-mode autograd
  (``torch.func.jvp`` vmapped over the ``n`` basis directions, all batch items at once),
  so ``f``/``h`` must be composable with ``torch.func`` (no ``.item()``, no in-place
  writes into their input).
- Every operation follows the dtype and device of ``x`` (float32 and float64); all
  tensors given to one call must share them. Covariances are symmetrised after each
  step, the update uses the Joseph form, and linear systems are solved through a
  Cholesky factor of the innovation covariance, never an explicit inverse.
- The outputs are differentiable with respect to all tensor inputs.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional

import torch
from torch import Tensor

from torch_artseg._checks import (
    broadcast_shapes,
    check_finite,
    check_floating,
    check_positive,
    check_same_device_dtype,
    check_shape,
    check_tensor,
)

__all__ = [
    "GaussianState",
    "UpdateResult",
    "ekf_predict",
    "ekf_update",
    "ExtendedKalmanFilter",
    "constant_velocity",
]

Fn = Callable[[Tensor], Tensor]
ResidualFn = Callable[[Tensor, Tensor], Tensor]

_LOG_2PI = math.log(2.0 * math.pi)


class GaussianState(NamedTuple):
    """Gaussian belief over a state vector.

    Attributes:
        x: mean, shape ``(..., n)``.
        P: covariance, shape ``(..., n, n)``, symmetric positive (semi-)definite.
    """

    x: Tensor
    P: Tensor


class UpdateResult(NamedTuple):
    """Result of :func:`ekf_update`.

    Attributes:
        state: posterior :class:`GaussianState` (the prior itself when ``z`` is None).
        innovation: ``y = residual(z, h(x))``, shape ``(..., m)``; masked-out components
            are 0. None when ``z`` is None.
        S: innovation covariance ``H P H^T + R``, shape ``(..., m, m)``; the rows and
            columns of masked-out components are replaced by those of the identity.
            None when ``z`` is None.
        mahalanobis: squared Mahalanobis distance ``y^T S^-1 y`` of the innovation,
            shape ``(...,)``; chi-square distributed with as many degrees of freedom as
            active components. None when ``z`` is None.
        log_likelihood: ``log N(y; 0, S)`` over the active components, shape ``(...,)``
            (0 for an item with no active component). None when ``z`` is None.
    """

    state: GaussianState
    innovation: Optional[Tensor]
    S: Optional[Tensor]
    mahalanobis: Optional[Tensor]
    log_likelihood: Optional[Tensor]


# ----------------------------------------------------------------------------- helpers


def _sym(A: Tensor) -> Tensor:
    return 0.5 * (A + A.transpose(-1, -2))


def _broadcast(shapes: dict[str, tuple[int, ...]]) -> torch.Size:
    try:
        return broadcast_shapes(*shapes.values())
    except RuntimeError:
        shown = ", ".join(f"{k}: {tuple(v)}" for k, v in shapes.items())
        raise ValueError(f"batch dimensions do not broadcast ({shown})") from None


def _check_state(state: GaussianState) -> tuple[Tensor, Tensor]:
    if not isinstance(state, tuple) or len(state) != 2:
        raise TypeError(
            f"state: expected a GaussianState(x, P), got {type(state).__name__}"
        )
    x, P = state
    check_tensor(x, "state.x")
    check_tensor(P, "state.P")
    check_floating(x, "state.x")
    if x.dim() < 1:
        raise ValueError(f"state.x: expected shape (..., n), got {tuple(x.shape)}")
    n = x.shape[-1]
    check_shape(P, ("*", n, n), "state.P")
    check_same_device_dtype(x, {"state.P": P}, "state.x")
    check_finite(x, "state.x")
    check_finite(P, "state.P")
    return x, P


def _check_matrix(A: Tensor, rows: int, cols: int, name: str, ref: Tensor) -> None:
    check_tensor(A, name)
    check_shape(A, ("*", rows, cols), name)
    check_same_device_dtype(ref, {name: A}, "state.x")
    check_finite(A, name)


def _jacobian(fn: Fn, x: Tensor, name: str) -> tuple[Tensor, Tensor]:
    """Value ``fn(x) (..., m)`` and batched Jacobian ``(..., m, n)`` by forward mode.

    One ``jvp`` per basis direction ``e_k``, applied to every batch item at once (valid
    because ``fn`` acts on each item independently), vmapped over ``k``.
    """
    n = x.shape[-1]
    eye = torch.eye(n, dtype=x.dtype, device=x.device)
    basis = eye.reshape((n,) + (1,) * (x.dim() - 1) + (n,)).expand((n,) + tuple(x.shape))

    def push(t: Tensor) -> tuple[Tensor, Tensor]:
        return torch.func.jvp(fn, (x,), (t,))

    if not callable(fn):
        raise TypeError(f"{name}: expected a callable, got {type(fn).__name__}")
    y, jt = torch.func.vmap(push, out_dims=(None, 0))(basis)
    return y, jt.movedim(0, -1)


def _check_output(y: Tensor, shape: tuple[int, ...], name: str, ref: Tensor) -> None:
    check_tensor(y, name)
    if tuple(y.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(y.shape)}")
    check_same_device_dtype(ref, {name: y}, "state.x")


# ----------------------------------------------------------------------------- predict


def ekf_predict(
    state: GaussianState,
    f: Optional[Fn],
    Q: Tensor,
    *,
    F: Optional[Tensor] = None,
) -> GaussianState:
    """EKF prediction ``x' = f(x)``, ``P' = F P F^T + Q`` (symmetrised).

    Args:
        state: prior ``GaussianState(x (..., n), P (..., n, n))``.
        f: transition ``(..., n) -> (..., n)`` on batched tensors, or None for the
            linear transition ``x' = F x`` (then ``F`` is required).
        Q: process noise covariance, shape ``(..., n, n)`` (broadcasts over the batch).
        F: transition Jacobian ``df/dx`` at ``x``, shape ``(..., n, n)``. Default None:
            computed from ``f`` by forward-mode autograd (``torch.func``). When both are
            given, ``f`` propagates the mean and ``F`` the covariance.

    Returns:
        The predicted ``GaussianState`` with the broadcast batch shape of the inputs.

    Raises:
        ValueError: wrong shapes, non-finite values, batch shapes that do not broadcast,
            or neither ``f`` nor ``F`` given.
        TypeError: non-tensor inputs, integer dtype, dtype/device mismatch.
    """
    x, P = _check_state(state)
    n = x.shape[-1]
    _check_matrix(Q, n, n, "Q", x)
    if F is not None:
        _check_matrix(F, n, n, "F", x)
    if f is None and F is None:
        raise ValueError("ekf_predict: expected a transition f or a matrix F, got neither")
    shapes = {"state.x": x.shape[:-1], "state.P": P.shape[:-2], "Q": Q.shape[:-2]}
    if F is not None:
        shapes["F"] = F.shape[:-2]
    batch = tuple(_broadcast(shapes))
    x = x.expand(batch + (n,))
    P = P.expand(batch + (n, n))

    if f is None:
        x_new = (F @ x.unsqueeze(-1)).squeeze(-1)
    elif F is None:
        x_new, F = _jacobian(f, x, "f")
    else:
        x_new = f(x)
    _check_output(x_new, batch + (n,), "f(x)", x)
    check_finite(x_new, "f(x)")
    check_finite(F, "F")
    P_new = _sym(F @ P @ F.transpose(-1, -2) + Q)
    return GaussianState(x_new, P_new)


# ----------------------------------------------------------------------------- update


def ekf_update(
    state: GaussianState,
    z: Optional[Tensor],
    h: Optional[Fn],
    R: Tensor,
    *,
    H: Optional[Tensor] = None,
    residual: Optional[ResidualFn] = None,
    mask: Optional[Tensor] = None,
) -> UpdateResult:
    """EKF measurement update with the Joseph-form covariance.

    ``y = residual(z, h(x))``, ``S = H P H^T + R``, ``K = P H^T S^-1`` (Cholesky solve),
    ``x' = x + K y``, ``P' = (I - K H) P (I - K H)^T + K R K^T`` (symmetrised).

    Args:
        state: prior ``GaussianState(x (..., n), P (..., n, n))``.
        z: measurement, shape ``(..., m)``; None skips the update (the prior is returned
            unchanged and all diagnostics are None).
        h: measurement function ``(..., n) -> (..., m)`` on batched tensors, or None for
            the linear measurement ``h(x) = H x`` (then ``H`` is required).
        R: measurement noise covariance, shape ``(..., m, m)``.
        H: measurement Jacobian ``dh/dx`` at ``x``, shape ``(..., m, n)``. Default None:
            computed from ``h`` by forward-mode autograd. When both are given, ``h``
            gives the predicted measurement and ``H`` the Jacobian.
        residual: ``residual(z, hx) -> (..., m)``; default ``z - hx``. Use it to wrap
            angles (e.g. ``torch.remainder(z - hx + pi, 2 pi) - pi``).
        mask: optional boolean ``(..., m)``, True = use this component. Masked-out
            components exert exactly no influence: their rows of ``H`` and their
            innovation are set to 0 and their rows/columns of ``R`` to those of the
            identity, which makes the gain's corresponding columns exactly 0 (this is the
            same as dropping the components, including their correlations in ``R``).
            Their entries of ``z`` may be NaN. An all-False row skips that item (it
            coasts on the prior) and gives ``mahalanobis = log_likelihood = 0``.

    Returns:
        :class:`UpdateResult` ``(state, innovation, S, mahalanobis, log_likelihood)``,
        all with the broadcast batch shape of the inputs.

    Raises:
        ValueError: wrong shapes, non-finite values (in the active components), batch
            shapes that do not broadcast, neither ``h`` nor ``H`` given, or an innovation
            covariance that is not positive definite.
        TypeError: non-tensor inputs, wrong dtypes, dtype/device mismatch.
    """
    x, P = _check_state(state)
    if z is None:
        return UpdateResult(GaussianState(x, P), None, None, None, None)
    n = x.shape[-1]
    check_tensor(z, "z")
    if z.dim() < 1:
        raise ValueError(f"z: expected shape (..., m), got {tuple(z.shape)}")
    m = z.shape[-1]
    check_same_device_dtype(x, {"z": z}, "state.x")
    _check_matrix(R, m, m, "R", x)
    if H is not None:
        _check_matrix(H, m, n, "H", x)
    if h is None and H is None:
        raise ValueError("ekf_update: expected a measurement function h or a matrix H, got neither")
    shapes = {"state.x": x.shape[:-1], "state.P": P.shape[:-2], "z": z.shape[:-1], "R": R.shape[:-2]}
    if H is not None:
        shapes["H"] = H.shape[:-2]
    if mask is not None:
        check_tensor(mask, "mask")
        if mask.dtype != torch.bool:
            raise TypeError(f"mask: expected a bool tensor, got dtype {mask.dtype}")
        check_shape(mask, ("*", m), "mask")
        if mask.device != x.device:
            raise TypeError(f"mask: expected device {x.device} like state.x, got {mask.device}")
        shapes["mask"] = mask.shape[:-1]
    batch = tuple(_broadcast(shapes))
    x = x.expand(batch + (n,))
    P = P.expand(batch + (n, n))
    z = z.expand(batch + (m,))

    if mask is not None:
        mask = mask.expand(batch + (m,))
        check_finite(z[mask], "z")
        z = torch.where(mask, z, torch.zeros((), dtype=z.dtype, device=z.device))
    else:
        check_finite(z, "z")

    # predicted measurement and Jacobian
    if h is None:
        hx = (H @ x.unsqueeze(-1)).squeeze(-1)
    elif H is None:
        hx, H = _jacobian(h, x, "h")
    else:
        hx = h(x)
    _check_output(hx, batch + (m,), "h(x)", x)
    H = H.expand(batch + (m, n))
    y = z - hx if residual is None else residual(z, hx)
    _check_output(y, batch + (m,), "residual(z, h(x))", x)

    if mask is not None:
        zero = torch.zeros((), dtype=x.dtype, device=x.device)
        y = torch.where(mask, y, zero)
        H = torch.where(mask.unsqueeze(-1), H, zero)
        both = mask.unsqueeze(-1) & mask.unsqueeze(-2)
        eye_m = torch.eye(m, dtype=x.dtype, device=x.device)
        R = torch.where(both, R, eye_m)
        m_eff = mask.sum(-1).to(x.dtype)
    else:
        m_eff = torch.full(batch, float(m), dtype=x.dtype, device=x.device)
    check_finite(hx if mask is None else hx[mask], "h(x)")
    check_finite(y, "residual(z, h(x))")
    check_finite(H, "H")

    PHt = P @ H.transpose(-1, -2)  # (..., n, m)
    S = _sym(H @ PHt + R)
    L, info = torch.linalg.cholesky_ex(S)
    if bool((info != 0).any()):
        raise ValueError(
            "ekf_update: expected a positive definite innovation covariance "
            f"S = H P H^T + R, got {int((info != 0).sum())} item(s) that are not"
        )
    Kt = torch.cholesky_solve(PHt.transpose(-1, -2), L)  # (..., m, n) = S^-1 H P
    K = Kt.transpose(-1, -2)
    x_new = x + (K @ y.unsqueeze(-1)).squeeze(-1)
    A = torch.eye(n, dtype=x.dtype, device=x.device) - K @ H
    P_new = _sym(A @ P @ A.transpose(-1, -2) + K @ R @ Kt)

    w = torch.linalg.solve_triangular(L, y.unsqueeze(-1), upper=False).squeeze(-1)
    maha = (w * w).sum(-1)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    loglik = -0.5 * (maha + logdet + m_eff * _LOG_2PI)
    return UpdateResult(GaussianState(x_new, P_new), y, S, maha, loglik)


# ----------------------------------------------------------------------------- class


class ExtendedKalmanFilter:
    """Stateful, batch-capable extended Kalman filter with a filterpy-like interface.

    Args:
        x: initial mean, shape ``(..., n)``.
        P: initial covariance, shape ``(..., n, n)`` (broadcast to the batch of ``x``).
        Q: default process noise ``(..., n, n)``. Default None: zero.
        R: default measurement noise ``(..., m, m)``. Default None: must be passed to
            :meth:`update`.
        f, F: default transition function / Jacobian (see :func:`ekf_predict`). Default
            None for both: the identity transition (the state coasts unchanged).
        h, H: default measurement function / Jacobian (see :func:`ekf_update`).
        residual: default residual hook for :meth:`update`.

    Attributes:
        x, P: current mean ``(..., n)`` and covariance ``(..., n, n)``.
        Q, R: default noise covariances.
        x_prior, P_prior: state after the last :meth:`predict`.
        x_post, P_post: state after the last :meth:`update`.
        z: last measurement (None after a skipped update).
        y, S, mahalanobis, log_likelihood: diagnostics of the last update (see
            :class:`UpdateResult`); None before any update and after ``update(None)``.
    """

    def __init__(
        self,
        x: Tensor,
        P: Tensor,
        *,
        Q: Optional[Tensor] = None,
        R: Optional[Tensor] = None,
        f: Optional[Fn] = None,
        F: Optional[Tensor] = None,
        h: Optional[Fn] = None,
        H: Optional[Tensor] = None,
        residual: Optional[ResidualFn] = None,
    ) -> None:
        check_tensor(x, "x")
        check_floating(x, "x")
        if x.dim() < 1:
            raise ValueError(f"x: expected shape (..., n), got {tuple(x.shape)}")
        n = x.shape[-1]
        check_tensor(P, "P")
        check_shape(P, ("*", n, n), "P")
        check_same_device_dtype(x, {"P": P}, "x")
        batch = tuple(_broadcast({"x": x.shape[:-1], "P": P.shape[:-2]}))
        self.x: Tensor = x.expand(batch + (n,)).clone()
        self.P: Tensor = P.expand(batch + (n, n)).clone()
        _check_state(GaussianState(self.x, self.P))
        self.Q: Tensor = (
            torch.zeros(n, n, dtype=x.dtype, device=x.device) if Q is None else Q
        )
        self.R: Optional[Tensor] = R
        self.f, self.F, self.h, self.H = f, F, h, H
        self.residual = residual
        self.x_prior, self.P_prior = self.x, self.P
        self.x_post, self.P_post = self.x, self.P
        self.z: Optional[Tensor] = None
        self.y: Optional[Tensor] = None
        self.S: Optional[Tensor] = None
        self.mahalanobis: Optional[Tensor] = None
        self.log_likelihood: Optional[Tensor] = None

    @property
    def dim_x(self) -> int:
        """State dimension ``n``."""
        return self.x.shape[-1]

    @property
    def state(self) -> GaussianState:
        """Current ``GaussianState(x, P)``."""
        return GaussianState(self.x, self.P)

    def predict(
        self,
        f: Optional[Fn] = None,
        *,
        F: Optional[Tensor] = None,
        Q: Optional[Tensor] = None,
    ) -> GaussianState:
        """Predict in place; return the prior ``GaussianState``.

        If ``f`` or ``F`` is given, that pair is used; otherwise the constructor's
        ``(f, F)``; if those are None too, the identity transition. ``Q`` defaults to
        ``self.Q``.
        """
        if f is None and F is None:
            f, F = self.f, self.F
        if f is None and F is None:
            F = torch.eye(self.dim_x, dtype=self.x.dtype, device=self.x.device)
        st = ekf_predict(self.state, f, self.Q if Q is None else Q, F=F)
        self.x, self.P = st
        self.x_prior, self.P_prior = st
        return st

    def update(
        self,
        z: Optional[Tensor],
        h: Optional[Fn] = None,
        *,
        H: Optional[Tensor] = None,
        R: Optional[Tensor] = None,
        residual: Optional[ResidualFn] = None,
        mask: Optional[Tensor] = None,
    ) -> UpdateResult:
        """Update in place with measurement ``z (..., m)`` (None: skip); return the result.

        If ``h`` or ``H`` is given, that pair is used; otherwise the constructor's
        ``(h, H)``. ``R`` and ``residual`` default to the constructor's. See
        :func:`ekf_update` for ``mask``.
        """
        if h is None and H is None:
            h, H = self.h, self.H
        R = self.R if R is None else R
        residual = self.residual if residual is None else residual
        if z is not None and R is None:
            raise ValueError("ExtendedKalmanFilter.update: expected R (here or in the constructor), got None")
        if z is None:
            res = UpdateResult(self.state, None, None, None, None)
        else:
            res = ekf_update(self.state, z, h, R, H=H, residual=residual, mask=mask)
        self.x, self.P = res.state
        self.x_post, self.P_post = res.state
        self.z = z
        self.y, self.S = res.innovation, res.S
        self.mahalanobis, self.log_likelihood = res.mahalanobis, res.log_likelihood
        return res

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(dim_x={self.dim_x}, batch={tuple(self.x.shape[:-1])}, "
            f"dtype={self.x.dtype}, device={self.x.device})"
        )


# ----------------------------------------------------------------------------- models


def constant_velocity(
    n: int,
    dt: float | Tensor,
    *,
    q: float | Tensor = 1.0,
    dtype: Optional[torch.dtype] = None,
    device: Optional[torch.device | str] = None,
) -> tuple[Tensor, Tensor]:
    """Linear constant-velocity transition for the state ``[params (n), rates (n)]``.

    ``F = [[I, dt I], [0, I]]`` and the continuous white-noise-acceleration process
    noise ``Q = [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) diag(q)``: each parameter's second
    derivative is white noise of spectral density ``q`` (units: parameter^2 / time^3),
    integrated exactly over one step of length ``dt``.

    Args:
        n: number of parameters (the state has ``2 n`` entries).
        dt: time step, a positive float or a tensor of shape ``(...)`` (per-item steps).
        q: spectral density, a float, or a tensor ``(n,)`` / ``(..., n)`` (per
            parameter, per item); must be >= 0. Default 1.0.
        dtype, device: of the result. Default None: those of ``dt`` or ``q`` if either
            is a tensor, else ``torch.get_default_dtype()`` on the CPU.

    Returns:
        ``(F, Q)``, shapes ``(..., 2n, 2n)`` (``F`` has the batch shape of ``dt``; ``Q``
        the broadcast batch shape of ``dt`` and ``q``).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n: expected a positive int, got {n!r}")
    ref = dt if isinstance(dt, Tensor) else (q if isinstance(q, Tensor) else None)
    if dtype is None:
        dtype = ref.dtype if ref is not None else torch.get_default_dtype()
    if device is None:
        device = ref.device if ref is not None else torch.device("cpu")
    if not dtype.is_floating_point:
        raise TypeError(f"dtype: expected a floating-point dtype, got {dtype}")
    dt_t = torch.as_tensor(dt, dtype=dtype, device=device)
    q_t = torch.as_tensor(q, dtype=dtype, device=device)
    check_finite(dt_t, "dt")
    check_finite(q_t, "q")
    check_positive(dt_t, "dt")
    check_positive(q_t, "q", allow_zero=True)
    if q_t.dim() == 0:
        q_t = q_t.expand(n)
    check_shape(q_t, ("*", n), "q")

    eye = torch.eye(n, dtype=dtype, device=device)
    zero = torch.zeros_like(eye)
    d = dt_t[..., None, None]
    top = torch.cat([eye.expand(d.shape[:-2] + (n, n)), d * eye], -1)
    bottom = torch.cat([zero, eye], -1).expand(d.shape[:-2] + (n, 2 * n))
    F = torch.cat([top, bottom], -2)

    qd = torch.diag_embed(q_t)  # (..., n, n)
    qd, d = torch.broadcast_tensors(qd, d)
    Q = torch.cat(
        [
            torch.cat([d**3 / 3.0 * qd, d**2 / 2.0 * qd], -1),
            torch.cat([d**2 / 2.0 * qd, d * qd], -1),
        ],
        -2,
    )
    return F, Q
