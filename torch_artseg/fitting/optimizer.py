"""First-order Lagrangian dynamics as a ``torch.optim.Optimizer`` (DESIGN.md §2).

The dynamics ``D dq/dt + K q = f_q`` integrated by explicit Euler give
``q <- q + dt D^-1 (f_q - K q)``. With ``f_q - K q = -grad E`` for the total
energy ``E`` (data energy + deformation energy ``1/2 q^T K q``), each step is a
gradient step preconditioned by the damping ``D``. Explicit Euler is stable
only for ``dt < 2 / lambda_max(D^-1 H)``; :class:`PhysicsOptimizer` keeps it
stable by adapting ``dt`` per batch item: a step that raises an item's energy
is undone for that item and its ``dt`` halved, an accepted step grows ``dt``.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

__all__ = ["PhysicsOptimizer", "max_stable_dt"]


def max_stable_dt(K: Tensor, damping: Tensor | float = 1.0, *, iterations: int = 50) -> Tensor:
    """Largest stable explicit-Euler step ``2 / lambda_max(D^-1 K)`` for ``D dq/dt = -K q``.

    Args:
        K: ``(..., n, n)`` symmetric positive semi-definite stiffness.
        damping: scalar or ``(..., n)`` diagonal of ``D``.

    Returns:
        ``(...)`` step bound (``inf`` where K is zero).
    """
    d = torch.as_tensor(damping, dtype=K.dtype, device=K.device)
    dinv_sqrt = d.expand(K.shape[:-1]).rsqrt()
    A = dinv_sqrt.unsqueeze(-1) * K * dinv_sqrt.unsqueeze(-2)
    lam = torch.linalg.eigvalsh(0.5 * (A + A.transpose(-1, -2)))[..., -1]
    return torch.where(lam > 0, 2.0 / lam.clamp_min(torch.finfo(K.dtype).tiny),
                       torch.full_like(lam, float("inf")))


class PhysicsOptimizer(torch.optim.Optimizer):
    """Explicit-Euler integration of first-order Lagrangian dynamics, batched.

    Parameter groups take a ``damping`` (float, or a tensor broadcastable to
    each parameter: a per-parameter, per-item diagonal of ``D``; default 1.0),
    or, with ``matrix=True`` in the group, a per-item symmetric positive
    definite matrix ``(B, P, P)`` over the group's parameters flattened per
    item and concatenated in order (a coupled damping, e.g. Gauss–Newton).
    Every parameter's first dimension is the batch item ``B``; the closure
    must zero the gradients, compute the per-item total energies ``(B,)``,
    call ``backward`` on their sum and return them (detached or not).

    Args:
        params: parameters or groups.
        dt: initial time step (default 1.0); kept per item.
        adaptive: undo energy-increasing steps per item and halve ``dt``;
            grow ``dt`` by ``grow`` on success (default True). With False,
            ``dt`` stays fixed and every finite step is accepted (plain
            explicit Euler; only non-finite steps are undone).
        grow, shrink: ``dt`` factors (defaults 1.25 and 0.5).
        dt_min, dt_max: bounds on ``dt`` (defaults 1e-8 and 1e3); an adaptive
            item whose step is still rejected at ``dt_min`` is marked converged.
        rtol, atol, patience: an item is *converged* after ``patience``
            consecutive quiet steps (defaults 1e-5, 1e-12, 3): an accepted step
            after which the preconditioned decrement ``g^T D^-1 g`` (the energy
            a unit step would remove) is at most ``rtol |E| + atol``, or a
            rejected step whose energy change is within that tolerance.
            Converged items are frozen. ``converged``, ``accepted``, ``dt`` and
            ``energy`` are exposed as ``(B,)`` tensors.
        project: optional callable applied in place to the proposed parameters
            before they are evaluated (constraints such as positive sizes), so
            that accepted energies are those of feasible parameters. Coordinates
            that it holds at a bound are decoupled from the others in a matrix
            damping (a projected Newton step; projecting the full coupled step
            can stall away from the constrained minimum) and do not count in
            the convergence test.
    """

    def __init__(self, params, *, dt: float = 1.0, damping: float | Tensor = 1.0, adaptive: bool = True,
                 grow: float = 1.25, shrink: float = 0.5, dt_min: float = 1e-8, dt_max: float = 1e3,
                 rtol: float = 1e-5, atol: float = 1e-12, patience: int = 3,
                 project: Callable[[], None] | None = None) -> None:
        if not dt > 0:
            raise ValueError(f"dt: expected > 0, got {dt}")
        if not (0 < shrink < 1 <= grow):
            raise ValueError(f"expected 0 < shrink < 1 <= grow, got shrink={shrink}, grow={grow}")
        super().__init__(params, dict(damping=damping))
        self.adaptive, self.grow, self.shrink = adaptive, grow, shrink
        self.dt_min, self.dt_max, self.dt0 = dt_min, dt_max, dt
        self.rtol, self.atol, self.patience = rtol, atol, patience
        self.project = project
        self._energy: Tensor | None = None
        self.dt: Tensor | None = None
        self.converged: Tensor | None = None
        self.stalled: Tensor | None = None  # (B,) stopped at dt_min without a decrease
        self._quiet: Tensor | None = None
        self.accepted: Tensor | None = None

    @property
    def energy(self) -> Tensor | None:
        """``(B,)`` the energies at the current (accepted) parameters, as of the last
        evaluation; None before the first step and after :meth:`reset`."""
        return self._energy

    # torch.optim.Optimizer wraps these two in ``torch._disable_dynamo``, whose first
    # call imports torch._dynamo (seconds of start-up, for a feature unused here)
    def add_param_group(self, param_group: dict) -> None:
        """Add a parameter group (a dict with ``params`` and optional ``damping``, ``matrix``, ``name``)."""
        if not isinstance(param_group, dict):
            raise TypeError(f"param_group: expected a dict, got {type(param_group).__name__}")
        params = param_group["params"]
        if isinstance(params, set):
            raise TypeError("param_group['params']: expected an ordered collection of tensors, got a set")
        params = [params] if isinstance(params, Tensor) else list(params)
        for q in params:
            if not isinstance(q, Tensor):
                raise TypeError(f"params: expected tensors, got {type(q).__name__}")
            if not q.is_leaf:
                raise ValueError("params: expected leaf tensors (the optimizer moves them in place)")
        seen = {id(q) for g in self.param_groups for q in g["params"]}
        if any(id(q) in seen for q in params):
            raise ValueError("params: some tensors appear in more than one parameter group")
        group = dict(param_group, params=params)
        for k, v in self.defaults.items():
            group.setdefault(k, v)
        self.param_groups.append(group)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Reset the gradients of all parameters (to None, or to zeros with ``set_to_none=False``)."""
        for g in self.param_groups:
            for q in g["params"]:
                if q.grad is None:
                    continue
                if set_to_none:
                    q.grad = None
                else:
                    q.grad.detach_()
                    q.grad.zero_()

    def _params(self):
        for g in self.param_groups:
            for p in g["params"]:
                if p.requires_grad:
                    yield g, p

    def _bview(self, t: Tensor, p: Tensor) -> Tensor:
        """Per-item ``t (B,)`` shaped to broadcast against ``p (B, ...)``, in its dtype."""
        if p.dim() > 1:
            t = t.reshape(-1, *([1] * (p.dim() - 1)))
        return t if t.dtype == p.dtype else t.to(p.dtype)

    @torch.no_grad()
    def _init(self, energy: Tensor) -> None:
        B = energy.shape[0]
        kw = dict(dtype=energy.dtype, device=energy.device)
        self.dt = torch.full((B,), self.dt0, **kw)
        self.converged = torch.zeros(B, dtype=torch.bool, device=energy.device)
        self.stalled = torch.zeros(B, dtype=torch.bool, device=energy.device)
        self._quiet = torch.zeros(B, dtype=torch.long, device=energy.device)
        self.accepted = torch.ones(B, dtype=torch.bool, device=energy.device)

    def step(self, closure: Callable[[], Tensor]) -> Tensor:  # type: ignore[override]
        """One Euler step for every unconverged item; returns the per-item energies ``(B,)``."""
        if closure is None:
            raise ValueError("closure: PhysicsOptimizer needs a closure returning per-item energies (B,)")
        if self._energy is None:
            with torch.enable_grad():
                e = closure()
            e = self._as_batch(e)
            self._init(e)
            self._energy = e.detach()
            self._save_grads()
        E0 = self._energy
        active = ~self.converged
        scale_b = self.dt * active.to(self.dt.dtype)
        # propose q + dt D^-1 (f_q - K q) = q - dt D^-1 grad E
        with torch.no_grad():
            steps, _, held = self._directions(scale_b)
            for _, p in self._params():
                self.state[p]["q0"] = p.detach().clone()
            for p, step in steps:
                p.sub_(self._bview(scale_b, p) * step)
            if self.project is not None:
                self.project()
        with torch.enable_grad():
            e1 = self._as_batch(closure()).detach()
        with torch.no_grad():
            ok = (e1 <= E0) | ~torch.isfinite(E0) if self.adaptive else torch.isfinite(e1)
            ok = ok & torch.isfinite(e1)
            ok = ok | ~active
            self.accepted = ok & active
            for g, p in self._params():
                st = self.state[p]
                okv = ok if p.dim() == 1 else ok.reshape(-1, *([1] * (p.dim() - 1)))
                p.copy_(torch.where(okv, p, st["q0"]))
                if p.grad is not None and "g0" in st:
                    st["g0"] = torch.where(okv, p.grad, st["g0"])
            e_new = torch.where(ok, e1, E0)
            tol = self.rtol * e_new.abs() + self.atol
            if self.adaptive:
                grown = torch.where(self.accepted, self.dt * self.grow, self.dt * self.shrink)
                self.dt = torch.where(active, grown.clamp(self.dt_min, self.dt_max), self.dt)
            # dt-independent convergence test: the preconditioned decrement
            # g^T D^-1 g (the energy a unit step would remove; over the
            # coordinates that ``project`` leaves free) is small
            # (the coordinates held at a bound are those of this step's projection test)
            _, dec, _ = self._directions(self.dt * active.to(self.dt.dtype), held=held)
            rel = dec <= tol
            # a rejected step whose energy change is within the tolerance also
            # counts as quiet: the item is stationary to within rtol
            flat = active & ~ok & torch.isfinite(e1) & ((e1 - E0).abs() <= self.rtol * E0.abs() + self.atol)
            self._quiet = torch.where((self.accepted & rel) | flat, self._quiet + 1,
                                      torch.where(self.accepted, torch.zeros_like(self._quiet), self._quiet))
            stuck = active & ~ok & (self.dt <= self.dt_min * 1.000001) if self.adaptive else torch.zeros_like(ok)
            # an item whose step shrank to dt_min without a decrease stops too, but is
            # reported in ``stalled`` rather than as converged by the decrement test
            self.stalled = self.stalled | (stuck & ~self.converged)
            self.converged = self.converged | (self._quiet >= self.patience) | stuck
            self._energy = e_new
        return e_new

    @torch.no_grad()
    def _directions(self, scale_b: Tensor, held: dict[int, Tensor] | None = None
                    ) -> tuple[list[tuple[Tensor, Tensor]], Tensor, dict[int, Tensor]]:
        """Steps ``D^-1 grad`` per parameter and the per-item decrement ``(B,)``.

        With ``project``, a trial step of ``scale_b`` (``dt`` per item) is
        projected to find the coordinates that the projection holds back (at a
        bound, pushed outwards: more than half of their move undone). Those are
        decoupled from the others in a matrix damping (a projected Newton step,
        which is a descent direction, unlike the projection of the full
        coupled step) and left out of the decrement. ``held`` from an earlier call skips
        that test (the decrement after a step uses the step's own held coordinates).
        Returns the steps, the decrement and the held coordinates.
        """
        B = scale_b.shape[0]
        if held is not None:
            return (*self._all_steps(held or None, scale_b), held)
        raw, dec = self._all_steps(None, scale_b)
        held = {}
        if self.project is not None and raw:
            saved = [p.detach().clone() for p, _ in raw]
            moves = [self._bview(scale_b, p) * st for p, st in raw]
            for (p, _), mv in zip(raw, moves):
                p.sub_(mv)
            self.project()
            # the test runs on all coordinates at once, flattened per item
            flat = [torch.cat([t.reshape(B, -1) for t in ts], -1) for ts in
                    ([p for p, _ in raw], saved, moves)]
            after, q0, mv = flat
            h_all = ((after - (q0 - mv)).abs() > 0.5 * mv.abs()) & (mv != 0)
            if bool(h_all.any()):
                k = 0
                for p, _ in raw:
                    n = math.prod(p.shape[1:])
                    h = h_all[:, k:k + n]
                    k += n
                    if bool(h.any()):
                        held[id(p)] = h.reshape(p.shape)
            for (p, _), q in zip(raw, saved):
                p.copy_(q)
        if held:
            return (*self._all_steps(held, scale_b), held)
        return raw, dec, held

    def _all_steps(self, held: dict[int, Tensor] | None, like: Tensor) -> tuple[list[tuple[Tensor, Tensor]], Tensor]:
        """The steps of every group and the decrement ``(B,)`` summed over the groups."""
        steps = []
        dec = torch.zeros(like.shape[0], dtype=like.dtype, device=like.device)
        for g in self.param_groups:
            st, d = self._group_steps(g, held)
            steps += st
            if d is not None:
                dec = dec + d.to(dec.dtype)
        return steps, dec

    def _group_steps(self, g: dict, held: dict[int, Tensor] | None = None
                     ) -> tuple[list[tuple[Tensor, Tensor]], Tensor | None]:
        """``D^-1 grad`` for each parameter of a group (diagonal or per-item matrix damping),
        and the group's share ``(B,)`` of the decrement ``g^T D^-1 g`` over the coordinates
        not held (None for a group without gradients).

        ``held`` maps ``id(p)`` to a bool mask of coordinates decoupled from
        the rest of a matrix damping (their rows and columns are cut, their
        diagonal kept) and left out of the decrement.
        """
        ps = [p for p in g["params"] if p.requires_grad and self.state[p].get("g0") is not None]
        if not ps:
            return [], None
        D = g["damping"]
        B = ps[0].shape[0]
        if g.get("matrix", False) and isinstance(D, Tensor):
            flat = torch.cat([self.state[p]["g0"].reshape(B, -1) for p in ps], -1)
            cut = None
            if held and any(id(p) in held for p in ps):
                cut = torch.cat([held.get(id(p), torch.zeros_like(p, dtype=torch.bool)).reshape(B, -1)
                                 for p in ps], -1)
                keep = (~cut).to(D.dtype)
                diag = torch.diagonal(D, dim1=-2, dim2=-1)
                D = D * keep.unsqueeze(-1) * keep.unsqueeze(-2) + torch.diag_embed(diag * cut.to(D.dtype))
            L, info = torch.linalg.cholesky_ex(D)
            if bool((info != 0).any()):
                raise ValueError("damping: expected symmetric positive definite (B, P, P) matrices")
            step = torch.cholesky_solve(flat.unsqueeze(-1), L).squeeze(-1)
            term = flat * step
            dec = (term if cut is None else term.masked_fill(cut, 0.0)).sum(-1)
            out, k = [], 0
            for p in ps:
                n = math.prod(p.shape[1:])
                out.append((p, step[:, k] if p.dim() == 1 else step[:, k:k + n].reshape(p.shape)))
                k += n
            return out, dec
        out = [(p, self.state[p]["g0"] / torch.as_tensor(D, dtype=p.dtype, device=p.device)) for p in ps]
        dec = None
        for p, st in out:
            term = self.state[p]["g0"] * st
            if held and id(p) in held:
                term = term.masked_fill(held[id(p)], 0.0)
            d = term.reshape(B, -1).sum(-1)
            dec = d if dec is None else dec + d
        return out, dec

    def _as_batch(self, e: Tensor) -> Tensor:
        if not isinstance(e, Tensor):
            raise TypeError(f"closure: expected it to return a Tensor of energies, got {type(e).__name__}")
        return e.reshape(1) if e.dim() == 0 else e

    @torch.no_grad()
    def _save_grads(self) -> None:
        for _, p in self._params():
            if p.grad is not None:
                self.state[p]["g0"] = p.grad.detach().clone()

    def reset(self) -> None:
        """Forget the cached energy (call after changing the problem, e.g. new correspondences or data)."""
        self._energy = None
