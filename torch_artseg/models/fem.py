"""Local deformations: cubic Hermite finite elements and thin-plate-under-tension stiffness.

The local displacement ``d`` of a part model (``p = s + d``, DESIGN.md §1) is a
C1 finite-element field whose nodal degrees of freedom are the nodal
displacements and their *physical* parameter derivatives (seed §2):

- :class:`ContourFEM` -- 2D closed contour, periodic parameter ``u in [-pi, pi)``,
  ``n_nodes`` equally spaced nodes ``u_k = -pi + k h``, ``h = 2 pi / n_nodes``;
  dofs ``(d, d_u)`` per node per coordinate; ``q`` has shape
  ``(..., n_nodes, 2, D)`` ``[node, (value, derivative), coordinate]``.
- :class:`GridFEM` -- 3D superquadric surface, latitude ``u in [-pi/2, pi/2]``
  (not periodic, ``nu`` nodes including both poles) by longitude
  ``v in [-pi, pi)`` (periodic, ``nv`` nodes); bicubic tensor-product elements
  with dofs ``(d, d_u, d_v, d_uv)`` per node per coordinate; ``q`` has shape
  ``(..., nu, nv, 4, D)``.

The stiffness is that of the thin plate under tension: ``K`` is the matrix of the
quadratic form ``integral w0 |d_u|^2 + w1 |d_uu|^2 du`` (2D) or
``integral w0 (|d_u|^2 + |d_v|^2) + w1 (|d_uu|^2 + 2 |d_uv|^2 + |d_vv|^2) du dv``
(3D) per coordinate, i.e. ``q_c^T K q_c`` equals that integral for the
interpolated field of coordinate ``c``. The deformation *energy* is
``E = 1/2 sum_c q_c^T K q_c`` (half the integral), so that its gradient is the
elastic force ``K q`` of the dynamics ``D dq/dt + K q = f_q`` (DESIGN.md §2).
``w0`` (tension) and ``w1`` (rigidity) are >= 0; ``K`` is symmetric positive
semi-definite with the constant fields in its null space.

Every function is differentiable (in ``q``, ``u``, ``v`` and the weights) and
follows the dtype and device of its tensor inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from .._checks import (
    broadcast_shapes,
    check_finite,
    check_floating,
    check_positive,
    check_same_device_dtype,
    check_shape,
    check_tensor,
)

__all__ = [
    "hermite_basis",
    "element_stiffness_1d",
    "ContourFEM",
    "GridFEM",
]

# Latitudes may exceed [-pi/2, pi/2] by this much (radians) to absorb rounding,
# e.g. float32(pi/2) > pi/2; the cubic of the end element is extrapolated there.
_U_TOL = 1e-5

# Element matrices of the 1D thin plate under tension in units of h (DESIGN.md §1):
# K_e = (w0 / (30 h) A + w1 / h^3 B) * s s^T, s = [1, h, 1, h].
_A_TENSION = (
    (36.0, 3.0, -36.0, 3.0),
    (3.0, 4.0, -3.0, -1.0),
    (-36.0, -3.0, 36.0, -3.0),
    (3.0, -1.0, -3.0, 4.0),
)
_B_BENDING = (
    (12.0, 6.0, -12.0, 6.0),
    (6.0, 4.0, -6.0, 2.0),
    (-12.0, -6.0, 12.0, -6.0),
    (6.0, 2.0, -6.0, 4.0),
)


# --------------------------------------------------------------------------- helpers


def _check_int(x: object, name: str, minimum: int) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(x).__name__}")
    if int(x) < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {int(x)}")
    return int(x)


def _check_scalar_input(x: object, name: str, *, allow_zero: bool) -> None:
    """Validate a weight or length given as a Python number or a tensor."""
    rel = ">= 0" if allow_zero else "> 0"
    if isinstance(x, Tensor):
        check_floating(x, name)
        check_finite(x, name)
        check_positive(x, name, allow_zero=allow_zero)
        return
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}: expected a float or a floating-point tensor, got {type(x).__name__}")
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite value, got {v}")
    if v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name}: expected a value {rel}, got {v}")


def _resolve_dtype_device(
    values: dict[str, object],
    dtype: torch.dtype | None,
    device: torch.device | str | None,
) -> tuple[torch.dtype, torch.device]:
    """dtype/device from explicit arguments, else from the tensor inputs, else defaults."""
    tensors = {k: v for k, v in values.items() if isinstance(v, Tensor)}
    if dtype is None or device is None:
        if tensors:
            ref_name, ref = next(iter(tensors.items()))
            others = {k: v for k, v in tensors.items() if k != ref_name}
            if dtype is None and device is None:
                check_same_device_dtype(ref, others, ref_name)
            dtype = ref.dtype if dtype is None else dtype
            device = ref.device if device is None else device
        else:
            dtype = torch.get_default_dtype() if dtype is None else dtype
            device = torch.device("cpu") if device is None else device
    if not dtype.is_floating_point:
        raise TypeError(f"dtype: expected a floating-point dtype, got {dtype}")
    return dtype, torch.device(device)


def _as(x: object, dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.as_tensor(x, dtype=dtype, device=device)


def _physical_basis(t: Tensor, h: float, derivative: int) -> Tensor:
    """Hermite basis in physical units: ``[H1^0, h H1^1, H2^0, h H2^1] / h^derivative``."""
    H = hermite_basis(t, derivative=derivative)
    scale = torch.tensor([1.0, h, 1.0, h], dtype=t.dtype, device=t.device) / h**derivative
    return H * scale


def _gather(qf: Tensor, idx: Tensor) -> Tensor:
    """``qf`` ``(*qb, M, D)``, ``idx`` ``(*ib, N, L)`` -> ``(*broadcast, N, L, D)``."""
    batch = broadcast_shapes(qf.shape[:-2], idx.shape[:-2])
    M, D = qf.shape[-2:]
    N, L = idx.shape[-2:]
    src = qf.expand(*batch, M, D)
    ix = idx.expand(*batch, N, L).reshape(*batch, N * L, 1).expand(*batch, N * L, D)
    return torch.gather(src, -2, ix).reshape(*batch, N, L, D)


def _assemble(Ke: Tensor, G: Tensor, n_dofs: int) -> Tensor:
    """Sum the element matrices ``Ke`` ``(..., L, L)`` into ``(..., n_dofs, n_dofs)``.

    ``G`` ``(n_elements, L)`` holds the global dof index of each local dof.
    """
    batch = Ke.shape[:-2]
    n_el, L = G.shape
    flat = (G[:, :, None] * n_dofs + G[:, None, :]).reshape(-1)
    src = Ke[..., None, :, :].expand(*batch, n_el, L, L).reshape(*batch, n_el * L * L)
    K = torch.zeros(*batch, n_dofs * n_dofs, dtype=Ke.dtype, device=Ke.device)
    K = K.index_add(-1, flat, src)
    return K.reshape(*batch, n_dofs, n_dofs)


def _element_energy(qf: Tensor, G: Tensor, Ke: Tensor) -> Tensor:
    """``1/2 sum_e sum_c q_e,c^T Ke q_e,c`` for ``qf`` ``(..., M, D)`` -> ``(...)``."""
    qe = qf[..., G, :]  # (..., n_el, L, D)
    Kq = torch.matmul(Ke[..., None, :, :], qe)
    return 0.5 * (qe * Kq).sum(dim=(-3, -2, -1))


def _check_param(x: Tensor, name: str) -> None:
    check_tensor(x, name)
    check_floating(x, name)
    if x.dim() < 1:
        raise ValueError(f"{name}: expected shape (..., N), got {tuple(x.shape)}")
    check_finite(x, name)


def _check_derivative(derivative: object, name: str = "derivative") -> int:
    if isinstance(derivative, bool) or not isinstance(derivative, (int, np.integer)):
        raise TypeError(f"{name}: expected an int in {{0, 1, 2}}, got {type(derivative).__name__}")
    if int(derivative) not in (0, 1, 2):
        raise ValueError(f"{name}: expected 0, 1 or 2, got {int(derivative)}")
    return int(derivative)


# --------------------------------------------------------------------------- 1D building blocks


def hermite_basis(t: Tensor, *, derivative: int = 0) -> Tensor:
    """Cubic Hermite shape functions of the seed (§2) or their derivatives in ``t``.

    ``[H1^0, H1^1, H2^0, H2^1](t)`` with ``H1^0 = 1 - 3t^2 + 2t^3``,
    ``H1^1 = t (t-1)^2``, ``H2^0 = t^2 (3 - 2t)``, ``H2^1 = t^2 (t-1)``: the
    functions weighting (value at 0, derivative at 0, value at 1, derivative at 1)
    of a cubic on the unit segment.

    Args:
        t: ``(...)`` local coordinate, floating point, normally in ``[0, 1]``
            (outside it the cubics are extrapolated).
        derivative: keyword-only, 0 (default), 1 or 2 -- order of the derivative
            with respect to ``t``.

    Returns:
        ``(..., 4)`` tensor, same dtype/device as ``t``.
    """
    check_tensor(t, "t")
    check_floating(t, "t")
    derivative = _check_derivative(derivative)
    if derivative == 0:
        t2 = t * t
        t3 = t2 * t
        cols = (1 - 3 * t2 + 2 * t3, t - 2 * t2 + t3, 3 * t2 - 2 * t3, t3 - t2)
    elif derivative == 1:
        t2 = t * t
        cols = (6 * t2 - 6 * t, 1 - 4 * t + 3 * t2, 6 * t - 6 * t2, 3 * t2 - 2 * t)
    else:
        cols = (12 * t - 6, 6 * t - 4, 6 - 12 * t, 6 * t - 2)
    return torch.stack(cols, dim=-1)


def element_stiffness_1d(
    h: Tensor | float,
    *,
    w0: Tensor | float,
    w1: Tensor | float,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Closed-form element matrix of ``integral_0^h w0 d_u^2 + w1 d_uu^2 du``.

    For the dofs ``[d_k, d'_k, d_{k+1}, d'_{k+1}]`` with physical derivatives
    (basis ``[H1^0, h H1^1, H2^0, h H2^1]`` at ``t = (u - u_k) / h``),
    the integral is ``q^T K_e q`` with (DESIGN.md §1)
    ``K_e = w0/(30h) [[36,3h,-36,3h],[3h,4h²,-3h,-h²],[-36,-3h,36,-3h],[3h,-h²,-3h,4h²]]
    + w1/h³ [[12,6h,-12,6h],[6h,4h²,-6h,2h²],[-12,-6h,12,-6h],[6h,2h²,-6h,4h²]]``.
    (``K_e = integral w0 N_u^T N_u + w1 N_uu^T N_uu du``, so that
    ``q^T K_e q`` is the element integral and ``1/2 q^T K_e q`` its energy.)

    Args:
        h: ``(...)`` element length (parameter units, > 0), float or tensor.
        w0: tension weight (>= 0), float or tensor broadcastable with ``h``.
        w1: rigidity weight (>= 0), float or tensor broadcastable with ``h``.
        dtype, device: keyword-only; default: those of the tensor arguments,
            else ``torch.get_default_dtype()`` on CPU.

    Returns:
        ``(..., 4, 4)`` symmetric matrix, the broadcast shape of ``h, w0, w1``.
    """
    _check_scalar_input(h, "h", allow_zero=False)
    _check_scalar_input(w0, "w0", allow_zero=True)
    _check_scalar_input(w1, "w1", allow_zero=True)
    dtype, device = _resolve_dtype_device({"h": h, "w0": w0, "w1": w1}, dtype, device)
    h_t, w0_t, w1_t = (_as(x, dtype, device) for x in (h, w0, w1))
    h_t, w0_t, w1_t = torch.broadcast_tensors(h_t, w0_t, w1_t)
    A = _as(_A_TENSION, dtype, device)
    B = _as(_B_BENDING, dtype, device)
    hh = h_t[..., None, None]
    one = torch.ones_like(h_t)
    s = torch.stack((one, h_t, one, h_t), dim=-1)
    base = (w0_t[..., None, None] / (30 * hh)) * A + (w1_t[..., None, None] / hh**3) * B
    return base * s[..., :, None] * s[..., None, :]


# --------------------------------------------------------------------------- 2D contour


@dataclass(frozen=True)
class ContourFEM:
    """Cubic Hermite finite elements on a closed 2D contour (periodic ``u``).

    Nodes ``u_k = -pi + k h``, ``k = 0 .. n_nodes-1``, ``h = 2 pi / n_nodes``;
    element ``k`` spans ``[u_k, u_k + h]`` and joins node ``k`` to node
    ``(k + 1) mod n_nodes`` (the last element closes the contour). Any ``u`` is
    wrapped into ``[-pi, pi)``.

    Local displacement ``q``: ``(..., n_nodes, 2, D)`` -- ``q[..., k, 0, :]`` is
    ``d(u_k)`` and ``q[..., k, 1, :]`` is ``d_u(u_k)`` (per radian of ``u``);
    ``D = 2`` for image contours. The flat dof vector used by
    :meth:`interpolation_matrix` and :meth:`stiffness` is
    ``q.reshape(..., 2 * n_nodes, D)``, dof ``2k + j`` = (node ``k``, ``j``).

    Args:
        n_nodes: number of nodes, >= 3.
    """

    n_nodes: int

    def __post_init__(self) -> None:
        _check_int(self.n_nodes, "n_nodes", 3)

    # ---- layout
    @property
    def h(self) -> float:
        """Element length in radians, ``2 pi / n_nodes``."""
        return 2 * math.pi / self.n_nodes

    @property
    def n_dofs(self) -> int:
        """Number of dofs per coordinate, ``2 * n_nodes``."""
        return 2 * self.n_nodes

    def nodes(self, *, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Tensor:
        """Node parameters ``u_k = -pi + k h``, shape ``(n_nodes,)``, radians."""
        dtype, device = _resolve_dtype_device({}, dtype, device)
        k = torch.arange(self.n_nodes, dtype=dtype, device=device)
        return -math.pi + k * self.h

    def zeros(
        self,
        batch_shape: Sequence[int] = (),
        *,
        dim: int = 2,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """Zero displacement ``q`` of shape ``(*batch_shape, n_nodes, 2, dim)``."""
        dtype, device = _resolve_dtype_device({}, dtype, device)
        return torch.zeros(*batch_shape, self.n_nodes, 2, dim, dtype=dtype, device=device)

    def _element_dofs(self, device: torch.device) -> Tensor:
        """``(n_nodes, 4)`` global dof indices of each element's local dofs."""
        k = torch.arange(self.n_nodes, device=device)
        k1 = (k + 1) % self.n_nodes
        return torch.stack((2 * k, 2 * k + 1, 2 * k1, 2 * k1 + 1), dim=-1)

    def _locate(self, u: Tensor, derivative: int) -> tuple[Tensor, Tensor]:
        """Element dof indices ``(..., N, 4)`` and physical basis ``(..., N, 4)``."""
        w = torch.remainder(u + math.pi, 2 * math.pi)  # [0, 2 pi), gradient 1
        s = w / self.h
        k = torch.floor(s.detach()).clamp(0, self.n_nodes - 1).to(torch.long)
        t = s - k.to(s.dtype)
        basis = _physical_basis(t, self.h, derivative)
        idx = self._element_dofs(u.device)[k]
        return idx, basis

    def _check_q(self, q: Tensor) -> None:
        check_tensor(q, "q")
        check_floating(q, "q")
        check_shape(q, ("*", self.n_nodes, 2, "D"), "q")

    # ---- interpolation
    def interpolation_matrix(self, u: Tensor, *, derivative: int = 0) -> Tensor:
        """Dense interpolation matrix ``L(u)`` (4 non-zeros per row).

        ``d^(derivative)(u) = L(u) @ q.reshape(..., 2 * n_nodes, D)``.

        Args:
            u: ``(..., N)`` contour parameters, radians (wrapped into ``[-pi, pi)``).
            derivative: keyword-only, 0 (default), 1 or 2 -- order of the
                derivative in ``u`` (per radian).

        Returns:
            ``(..., N, 2 * n_nodes)``, dtype/device of ``u``.
        """
        _check_param(u, "u")
        derivative = _check_derivative(derivative)
        idx, basis = self._locate(u, derivative)
        L = torch.zeros(*u.shape, self.n_dofs, dtype=u.dtype, device=u.device)
        return L.scatter_add(-1, idx, basis)

    def displacement(self, q: Tensor, u: Tensor, *, derivative: int = 0) -> Tensor:
        """Local displacement ``d(u)`` (or its ``u`` derivative) at contour parameters ``u``.

        Gathers the 4 dofs of the element holding each ``u``; equal to
        ``interpolation_matrix(u) @ q.reshape(..., 2 * n_nodes, D)``.

        Args:
            q: ``(..., n_nodes, 2, D)`` nodal dofs (see class docstring).
            u: ``(..., N)`` contour parameters, radians; batch dims broadcast with ``q``'s.
            derivative: keyword-only, 0 (default), 1 or 2 -- order of the
                derivative in ``u`` (per radian).

        Returns:
            ``(..., N, D)``, same dtype/device as ``q``.
        """
        self._check_q(q)
        _check_param(u, "u")
        check_same_device_dtype(q, {"u": u}, "q")
        derivative = _check_derivative(derivative)
        idx, basis = self._locate(u, derivative)
        qf = q.reshape(*q.shape[:-3], self.n_dofs, q.shape[-1])
        dofs = _gather(qf, idx)  # (..., N, 4, D)
        return (basis[..., None] * dofs).sum(dim=-2)

    # ---- energy
    def element_stiffness(
        self,
        *,
        w0: Tensor | float,
        w1: Tensor | float,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """The (uniform) element matrix, :func:`element_stiffness_1d` with ``h = self.h``; ``(..., 4, 4)``."""
        dtype, device = _resolve_dtype_device({"w0": w0, "w1": w1}, dtype, device)
        return element_stiffness_1d(self.h, w0=w0, w1=w1, dtype=dtype, device=device)

    def stiffness(
        self,
        *,
        w0: Tensor | float,
        w1: Tensor | float,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """Assembled stiffness matrix of the closed contour.

        ``sum_c q_c^T K q_c = integral_{-pi}^{pi} w0 |d_u|^2 + w1 |d_uu|^2 du``
        with ``q_c = q[..., c].reshape(..., 2 * n_nodes)``; the energy is half of it.

        Args:
            w0: tension weight >= 0 (float or tensor ``(...)``).
            w1: rigidity weight >= 0 (float or tensor ``(...)``).
            dtype, device: keyword-only; default: those of tensor weights, else
                ``torch.get_default_dtype()`` on CPU.

        Returns:
            ``(..., 2 * n_nodes, 2 * n_nodes)`` symmetric PSD matrix; constant
            fields (``d = c``, ``d_u = 0``) are in its null space.
        """
        Ke = self.element_stiffness(w0=w0, w1=w1, dtype=dtype, device=device)
        return _assemble(Ke, self._element_dofs(Ke.device), self.n_dofs)

    def energy(self, q: Tensor, *, w0: Tensor | float, w1: Tensor | float) -> Tensor:
        """Deformation energy ``1/2 sum_c q_c^T K q_c`` of ``q`` ``(..., n_nodes, 2, D)``.

        Equals ``1/2 integral w0 |d_u|^2 + w1 |d_uu|^2 du`` of the interpolated
        field; its gradient in ``q`` is ``K q`` (the elastic force).

        Computed element by element (no dense ``K``). Tensor weights broadcast
        with the batch dims of ``q``. Returns ``(...)``, dtype/device of ``q``.
        """
        self._check_q(q)
        Ke = self.element_stiffness(w0=w0, w1=w1, dtype=q.dtype, device=q.device)
        qf = q.reshape(*q.shape[:-3], self.n_dofs, q.shape[-1])
        return _element_energy(qf, self._element_dofs(q.device), Ke)


# --------------------------------------------------------------------------- 3D grid


@dataclass(frozen=True)
class GridFEM:
    """Bicubic Hermite finite elements on the superquadric ``(u, v)`` grid.

    Latitude nodes ``u_i = -pi/2 + i hu``, ``i = 0 .. nu-1``, ``hu = pi / (nu - 1)``
    (both poles are nodes; ``u`` is not periodic and must lie in
    ``[-pi/2, pi/2]`` up to ``1e-5`` rad of rounding). Longitude nodes
    ``v_j = -pi + j hv``, ``hv = 2 pi / nv``, periodic (``v`` is wrapped into
    ``[-pi, pi)``, node ``nv`` is node 0). ``(nu - 1) * nv`` elements.

    Local displacement ``q``: ``(..., nu, nv, 4, D)`` -- ``q[..., i, j, :, c]`` is
    ``(d, d_u, d_v, d_uv)`` of coordinate ``c`` at node ``(u_i, v_j)``, physical
    derivatives per radian; ``D = 3`` for surfaces. The flat dof vector is
    ``q.reshape(..., nu * nv * 4, D)``, dof ``(i * nv + j) * 4 + m``.

    The element shape functions are tensor products ``N_u(u) N_v(v)`` of the
    1D Hermite basis: the field reproduces any bicubic polynomial on an element.

    Note: nodes on a pole row map to one point of the superquadric, yet their
    dofs are independent; keep pole displacements consistent (or stiff) when
    gluing the surface.

    Args:
        nu: number of latitude nodes, >= 2.
        nv: number of longitude nodes, >= 3.
    """

    nu: int
    nv: int

    def __post_init__(self) -> None:
        _check_int(self.nu, "nu", 2)
        _check_int(self.nv, "nv", 3)

    # ---- layout
    @property
    def hu(self) -> float:
        """Latitude element length, ``pi / (nu - 1)`` radians."""
        return math.pi / (self.nu - 1)

    @property
    def hv(self) -> float:
        """Longitude element length, ``2 pi / nv`` radians."""
        return 2 * math.pi / self.nv

    @property
    def n_dofs(self) -> int:
        """Number of dofs per coordinate, ``4 * nu * nv``."""
        return 4 * self.nu * self.nv

    @property
    def n_elements(self) -> int:
        """Number of elements, ``(nu - 1) * nv``."""
        return (self.nu - 1) * self.nv

    def nodes(
        self, *, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> tuple[Tensor, Tensor]:
        """Node parameters ``(u_nodes (nu,), v_nodes (nv,))``, radians."""
        dtype, device = _resolve_dtype_device({}, dtype, device)
        i = torch.arange(self.nu, dtype=dtype, device=device)
        j = torch.arange(self.nv, dtype=dtype, device=device)
        return -math.pi / 2 + i * self.hu, -math.pi + j * self.hv

    def zeros(
        self,
        batch_shape: Sequence[int] = (),
        *,
        dim: int = 3,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """Zero displacement ``q`` of shape ``(*batch_shape, nu, nv, 4, dim)``."""
        dtype, device = _resolve_dtype_device({}, dtype, device)
        return torch.zeros(*batch_shape, self.nu, self.nv, 4, dim, dtype=dtype, device=device)

    def _local_dofs(self, iu: Tensor, iv: Tensor) -> Tensor:
        """Global dof indices ``(..., 16)`` of the elements ``(iu, iv)``.

        Local order ``l = ((2 a + b) * 4 + m)``: corner ``a`` in u (0: ``u_i``,
        1: ``u_{i+1}``), corner ``b`` in v, dof ``m`` in ``(d, d_u, d_v, d_uv)``.
        """
        dev = iu.device
        a = torch.tensor([0, 0, 1, 1], device=dev)
        b = torch.tensor([0, 1, 0, 1], device=dev)
        m = torch.arange(4, device=dev)
        node_u = iu[..., None] + a  # (..., 4)
        node_v = (iv[..., None] + b) % self.nv
        node = node_u * self.nv + node_v
        return (node[..., :, None] * 4 + m).reshape(*node.shape[:-1], 16)

    def _element_dofs(self, device: torch.device) -> Tensor:
        """``(n_elements, 16)`` global dof indices, element ``e = i * nv + j``."""
        iu = torch.arange(self.nu - 1, device=device).repeat_interleave(self.nv)
        iv = torch.arange(self.nv, device=device).repeat(self.nu - 1)
        return self._local_dofs(iu, iv)

    @staticmethod
    def _tensor_basis(Nu: Tensor, Nv: Tensor) -> Tensor:
        """Bicubic basis ``(..., 16)`` in local order from 1D bases ``(..., 4)``."""
        Pu = Nu.reshape(*Nu.shape[:-1], 2, 2)  # [a, du-order]
        Pv = Nv.reshape(*Nv.shape[:-1], 2, 2)  # [b, dv-order]
        # [a, b, dv, du] so that m = 2 dv + du: (d, d_u, d_v, d_uv)
        P = Pu[..., :, None, None, :] * Pv[..., None, :, :, None]
        return P.reshape(*P.shape[:-4], 16)

    def _locate(self, u: Tensor, v: Tensor, derivative: tuple[int, int]) -> tuple[Tensor, Tensor]:
        su = (u + math.pi / 2) / self.hu
        iu = torch.floor(su.detach()).clamp(0, self.nu - 2).to(torch.long)
        tu = su - iu.to(su.dtype)
        w = torch.remainder(v + math.pi, 2 * math.pi)
        sv = w / self.hv
        iv = torch.floor(sv.detach()).clamp(0, self.nv - 1).to(torch.long)
        tv = sv - iv.to(sv.dtype)
        Nu = _physical_basis(tu, self.hu, derivative[0])
        Nv = _physical_basis(tv, self.hv, derivative[1])
        return self._local_dofs(iu, iv), self._tensor_basis(Nu, Nv)

    def _check_uv(self, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        _check_param(u, "u")
        _check_param(v, "v")
        check_same_device_dtype(u, {"v": v}, "u")
        lim = math.pi / 2 + _U_TOL
        if bool((u.detach().abs() > lim).any()):
            raise ValueError(
                f"u: expected latitudes in [-pi/2, pi/2], got range "
                f"[{float(u.min()):.6g}, {float(u.max()):.6g}]"
            )
        try:
            u, v = torch.broadcast_tensors(u, v)
        except RuntimeError as exc:
            raise ValueError(
                f"u, v: expected broadcastable shapes (..., N), got {tuple(u.shape)} and {tuple(v.shape)}"
            ) from exc
        return u, v

    def _check_q(self, q: Tensor) -> None:
        check_tensor(q, "q")
        check_floating(q, "q")
        check_shape(q, ("*", self.nu, self.nv, 4, "D"), "q")

    @staticmethod
    def _check_derivative_pair(derivative: object) -> tuple[int, int]:
        if not isinstance(derivative, (tuple, list)) or len(derivative) != 2:
            raise TypeError(f"derivative: expected a pair (order in u, order in v), got {derivative!r}")
        return _check_derivative(derivative[0], "derivative[0]"), _check_derivative(derivative[1], "derivative[1]")

    # ---- interpolation
    def interpolation_matrix(self, u: Tensor, v: Tensor, *, derivative: tuple[int, int] = (0, 0)) -> Tensor:
        """Dense interpolation matrix ``L(u, v)`` (16 non-zeros per row).

        ``d(u, v) = L(u, v) @ q.reshape(..., nu * nv * 4, D)``.

        Args:
            u: ``(..., N)`` latitudes in ``[-pi/2, pi/2]``, radians.
            v: ``(..., N)`` longitudes (wrapped into ``[-pi, pi)``), broadcastable with ``u``.
            derivative: keyword-only pair ``(ku, kv)``, each 0, 1 or 2: returns
                the matrix of ``d^(ku+kv) / du^ku dv^kv``. Default ``(0, 0)``.

        Returns:
            ``(..., N, nu * nv * 4)``, dtype/device of ``u``.
        """
        u, v = self._check_uv(u, v)
        der = self._check_derivative_pair(derivative)
        idx, basis = self._locate(u, v, der)
        L = torch.zeros(*u.shape, self.n_dofs, dtype=u.dtype, device=u.device)
        return L.scatter_add(-1, idx, basis)

    def displacement(self, q: Tensor, u: Tensor, v: Tensor, *, derivative: tuple[int, int] = (0, 0)) -> Tensor:
        """Local displacement ``d(u, v)`` (or a partial derivative of it).

        Gathers the 16 dofs of the element holding each ``(u, v)``; equal to
        ``interpolation_matrix(u, v) @ q.reshape(..., nu * nv * 4, D)``.

        Args:
            q: ``(..., nu, nv, 4, D)`` nodal dofs (see class docstring).
            u: ``(..., N)`` latitudes in ``[-pi/2, pi/2]``, radians.
            v: ``(..., N)`` longitudes, radians; ``u``, ``v`` and ``q``'s batch dims broadcast.
            derivative: keyword-only pair ``(ku, kv)``, each 0, 1 or 2; default ``(0, 0)``.

        Returns:
            ``(..., N, D)``, dtype/device of ``q``.
        """
        self._check_q(q)
        u, v = self._check_uv(u, v)
        check_same_device_dtype(q, {"u": u}, "q")
        der = self._check_derivative_pair(derivative)
        idx, basis = self._locate(u, v, der)
        qf = q.reshape(*q.shape[:-4], self.n_dofs, q.shape[-1])
        dofs = _gather(qf, idx)  # (..., N, 16, D)
        return (basis[..., None] * dofs).sum(dim=-2)

    # ---- energy
    def element_stiffness(
        self,
        *,
        w0: Tensor | float,
        w1: Tensor | float,
        n_quad: int = 4,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """Element matrix ``(..., 16, 16)`` (local dof order of the class) by Gauss–Legendre quadrature.

        Matrix of the quadratic form
        ``integral w0 (|d_u|^2 + |d_v|^2) + w1 (|d_uu|^2 + 2 |d_uv|^2 + |d_vv|^2) du dv``
        over one ``hu x hv`` element (``q_e^T K_e q_e`` = the integral). ``n_quad`` points per direction (default 4)
        integrate the bicubic integrand (degree <= 6 per variable) exactly.
        """
        _check_scalar_input(w0, "w0", allow_zero=True)
        _check_scalar_input(w1, "w1", allow_zero=True)
        n_quad = _check_int(n_quad, "n_quad", 1)
        dtype, device = _resolve_dtype_device({"w0": w0, "w1": w1}, dtype, device)
        w0_t, w1_t = torch.broadcast_tensors(_as(w0, dtype, device), _as(w1, dtype, device))
        x, wq = np.polynomial.legendre.leggauss(n_quad)
        t = _as((x + 1) / 2, dtype, device)
        wt = _as(wq / 2, dtype, device)
        tu, tv = torch.meshgrid(t, t, indexing="ij")
        tu, tv = tu.reshape(-1), tv.reshape(-1)
        wgt = (wt[:, None] * wt[None, :]).reshape(-1) * (self.hu * self.hv)

        def B(ku: int, kv: int) -> Tensor:  # (Q, 16)
            return self._tensor_basis(_physical_basis(tu, self.hu, ku), _physical_basis(tv, self.hv, kv))

        def gram(Bm: Tensor) -> Tensor:  # integral Bm^T Bm over the element
            G = torch.einsum("q,qi,qj->ij", wgt, Bm, Bm)
            return 0.5 * (G + G.T)  # exactly symmetric despite rounding

        K0 = gram(B(1, 0)) + gram(B(0, 1))
        K1 = gram(B(2, 0)) + 2 * gram(B(1, 1)) + gram(B(0, 2))
        return w0_t[..., None, None] * K0 + w1_t[..., None, None] * K1

    def stiffness(
        self,
        *,
        w0: Tensor | float,
        w1: Tensor | float,
        n_quad: int = 4,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """Assembled stiffness ``(..., nu*nv*4, nu*nv*4)`` of the surface.

        ``sum_c q_c^T K q_c = integral w0 (|d_u|^2 + |d_v|^2) + w1 (|d_uu|^2 + 2 |d_uv|^2 + |d_vv|^2) du dv``,
        ``q_c = q[..., c].reshape(..., nu * nv * 4)``; the energy is half of it.
        The integral is in parameter space (``du dv``, no surface metric).

        Args:
            w0: tension weight >= 0; w1: rigidity weight >= 0 (floats or tensors ``(...)``).
            n_quad: Gauss–Legendre points per direction per element (default 4, exact).
            dtype, device: keyword-only; default: those of tensor weights, else
                ``torch.get_default_dtype()`` on CPU.

        Returns:
            Symmetric PSD matrix; constant fields are in its null space (and,
            when ``w0 = 0``, fields linear in ``u``).
        """
        Ke = self.element_stiffness(w0=w0, w1=w1, n_quad=n_quad, dtype=dtype, device=device)
        return _assemble(Ke, self._element_dofs(Ke.device), self.n_dofs)

    def energy(self, q: Tensor, *, w0: Tensor | float, w1: Tensor | float, n_quad: int = 4) -> Tensor:
        """Deformation energy ``1/2 sum_c q_c^T K q_c`` of ``q`` ``(..., nu, nv, 4, D)``.

        Equals half the stiffness integral of the interpolated field; its
        gradient in ``q`` is ``K q``.

        Computed element by element (no dense ``K``). Tensor weights broadcast
        with the batch dims of ``q``. Returns ``(...)``, dtype/device of ``q``.
        """
        self._check_q(q)
        Ke = self.element_stiffness(w0=w0, w1=w1, n_quad=n_quad, dtype=q.dtype, device=q.device)
        qf = q.reshape(*q.shape[:-4], self.n_dofs, q.shape[-1])
        return _element_energy(qf, self._element_dofs(q.device), Ke)
