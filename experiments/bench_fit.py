"""Throughput of batched fitting: torch ``fit_part`` on B contours at once versus the
same fits done one by one with ``scipy.optimize.least_squares``.

Data: B noisy bent superellipse contours (B in 1, 4, 16, 64, 256), N = 500 points
each, equally spaced in arc length, generated with :class:`PartModel` itself, plus
isotropic Gaussian noise of standard deviation 1 % of the part's length
``L = 2 a0 a2`` per coordinate (seeded ``torch.Generator``).

Both methods fit the same model (pose, a1, a2, eps, taper, b0, b1, b2; ``a0 = 1``)
from the same start (:func:`init_from_moments`) to the same objective, the data's
distances to the nearest point of the model contour, sampled at 192 points and
joined into a closed polyline (fit_part's ``n_samples``):

- ``torch``: one batched ``fit_part(points)`` call with default options
  (correspondences by the vertex-seeded search); ``torch_exact`` uses the
  exhaustive segment search (``search="segment"``), to show that the faster
  search changes nothing in the result.
- ``scipy``: for each item, ``least_squares`` (trust-region reflective, bounds
  like fit_part's projection, ``x_scale="jac"``) on a numpy port of the same
  model formulas; residuals = exact point-to-polyline distances (vectorised
  numpy), Jacobian = analytic by the envelope theorem,
  ``dr_i/dq = -n_i . dx/dq(u_i)`` at the correspondence ``u_i`` (dx/dq by
  central differences of the model at fixed ``u``), i.e. the fast Gauss-Newton
  baseline, not finite differences of the whole residual. Stopping:
  ``ftol = xtol = 1e-6``, ``gtol = 1e-8``.

The rms error of each fit is measured the same way for both: distance of the
data to the fitted model sampled at 2000 points (torch), reported relative to
the rms error of the true parameters (1.0 = as good as the truth).

Writes ``experiments/out/bench_fit.csv`` and prints a table. ``--quick`` runs
B in 1, 4, 16 with 200 points. Threads: torch runs with ``--threads`` intra-op
threads (default 1, like the single-threaded numpy baseline; on a small shared
machine more threads on these small tensors mostly wait on each other).
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torch_artseg.fitting.correspondence import closest_points
from torch_artseg.fitting.fit import fit_part, init_from_moments
from torch_artseg.models.part import GlobalDeformation, PartModel, PartParams, Pose, Shape, contour_u, part_points

N_SAMPLES = 192  # model samples of the contour polyline (fit_part's default n_samples)


# --------------------------------------------------------------------------- data


def true_params(B: int, *, seed: int, dtype=torch.float64) -> PartParams:
    """Bent parts: L = 80..120 px, width 25-40 % of L, total bend 0.4-1.0 rad over 80 % of L."""
    g = torch.Generator().manual_seed(seed)

    def U(lo, hi):
        return (lo + (hi - lo) * torch.rand(B, generator=g, dtype=torch.float64)).to(dtype)

    a2 = U(40.0, 60.0)
    sign = torch.where(torch.rand(B, generator=g) < 0.5, -1.0, 1.0).to(dtype)
    b1, b2 = -0.4 * a2, 0.4 * a2
    return PartParams(
        Pose(torch.stack([U(80.0, 120.0), U(80.0, 120.0)], -1), U(-math.pi, math.pi)),
        Shape(torch.ones_like(a2), a2 * U(0.25, 0.4), a2, None, U(0.45, 0.9)),
        GlobalDeformation(torch.zeros_like(a2), U(0.4, 1.0) * sign / (b2 - b1), b1, b2), None)


def arclength_u(model: PartModel, N: int, dense: int = 4096) -> torch.Tensor:
    dtype = model.translation.dtype
    ud = contour_u(dense, dtype=dtype)
    with torch.no_grad():
        pts = model(ud)
    B = pts.shape[0]
    seg = (torch.roll(pts, -1, 1) - pts).norm(dim=-1)
    s = torch.cat([torch.zeros(B, 1, dtype=dtype), seg.cumsum(-1)], -1)
    ue = torch.cat([ud, ud[:1] + 2 * math.pi]).expand(B, -1).contiguous()
    target = s[:, -1:] * torch.arange(N, dtype=dtype) / N
    k = torch.searchsorted(s, target).clamp(1, dense)
    s0, s1, u0, u1 = s.gather(1, k - 1), s.gather(1, k), ue.gather(1, k - 1), ue.gather(1, k)
    u = u0 + (target - s0) / (s1 - s0) * (u1 - u0)
    return torch.remainder(u + math.pi, 2 * math.pi) - math.pi


def make_data(B: int, N: int, *, seed: int, dtype=torch.float64) -> tuple[torch.Tensor, PartParams]:
    p = true_params(B, seed=seed, dtype=dtype)
    model = PartModel.from_params(p)
    with torch.no_grad():
        x = model(arclength_u(model, N))
    g = torch.Generator().manual_seed(seed + 1)
    L = (2 * p.shape.a0 * p.shape.a2).reshape(-1, 1, 1)
    return x + 0.01 * L * torch.randn(x.shape, generator=g, dtype=torch.float64).to(dtype), p


def rms_error(params: PartParams, data: torch.Tensor, n: int = 2000) -> torch.Tensor:
    """(B,) rms distance of the data to the model contour sampled at n points."""
    with torch.no_grad():
        pts = PartModel.from_params(params)(contour_u(n, dtype=data.dtype))
        return closest_points(data, pts).sq_dist.mean(-1).sqrt()


# --------------------------------------------------------------------------- numpy port


NAMES = ("tx", "ty", "theta", "a1", "a2", "eps", "taper", "b0", "b1", "b2")
KNEE = 1e-6  # signed-power knee of torch_artseg.geometry.primitives in float64


def _signed_power(x: np.ndarray, e: float) -> np.ndarray:
    ax = np.abs(x)
    big = ax >= KNEE
    out = np.empty_like(x)
    out[big] = np.sign(x[big]) * ax[big] ** e
    out[~big] = x[~big] * KNEE ** (e - 1.0)
    return out


def model_points(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, 2) world points of the 2D part model at contour parameters u (a0 = 1)."""
    tx, ty, th, a1, a2, e, tp, b0, b1, b2 = q
    x = a1 * _signed_power(np.cos(u), e)
    y = a2 * _signed_power(np.sin(u), e)
    x = x * (1.0 + tp * y / a2)                      # tapering
    lo, hi = min(b1, b2), max(b1, b2)                # piecewise bending, seed eq. (1-2)
    y0 = 0.5 * (b1 + b2)
    yh = np.clip(y, lo, hi)
    s = yh - y0
    t = b0 * s
    c, sn = np.cos(t), np.sin(t)
    sinc = np.sinc(t / np.pi)                        # sin(t) / t
    versinc = 0.5 * t * np.sinc(t / (2 * np.pi)) ** 2  # (1 - cos t) / t
    X = c * x + s * versinc + sn * (y - yh)
    Y = -sn * x + y0 + s * sinc + c * (y - yh)
    ct, st = math.cos(th), math.sin(th)
    return np.stack([tx + ct * X - st * Y, ty + st * X + ct * Y], -1)


def nearest_on_polyline(P: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact nearest points of P (N, 2) on the closed polyline A (M, 2): (point, segment j, s)."""
    AB = np.roll(A, -1, axis=0) - A
    L2 = np.maximum((AB * AB).sum(-1), 1e-300)
    PA = P[:, None, :] - A[None, :, :]
    t = np.clip((PA * AB[None]).sum(-1) / L2, 0.0, 1.0)
    R = PA - t[..., None] * AB[None]
    j = np.argmin((R * R).sum(-1), axis=1)
    s = t[np.arange(P.shape[0]), j]
    return A[j] + s[:, None] * AB[j], j, s


class ScipyProblem:
    """Residuals and envelope-theorem Jacobian for one item."""

    def __init__(self, data: np.ndarray, n_samples: int = N_SAMPLES):
        self.data = data
        self.u_s = -np.pi + np.arange(n_samples) * (2 * np.pi / n_samples)
        self.h = 2 * np.pi / n_samples
        self._key = None

    def _corr(self, q: np.ndarray):
        key = q.tobytes()
        if key != self._key:
            pts, j, s = nearest_on_polyline(self.data, model_points(q, self.u_s))
            diff = self.data - pts
            r = np.sqrt((diff * diff).sum(-1))
            self._key, self._c = key, (r, diff, self.u_s[j] + s * self.h)
        return self._c

    def fun(self, q: np.ndarray) -> np.ndarray:
        return self._corr(q)[0]

    def jac(self, q: np.ndarray) -> np.ndarray:
        r, diff, u = self._corr(q)
        n = diff / np.maximum(r, 1e-12)[:, None]
        J = np.empty((u.shape[0], q.shape[0]))
        scale = np.array([1, 1, 0.01, 1, 1, 0.01, 0.01, 1e-4, 1, 1], dtype=np.float64) * 1e-4
        for k in range(q.shape[0]):
            dq = np.zeros_like(q)
            dq[k] = scale[k] * max(1.0, abs(q[k]))
            dx = (model_points(q + dq, u) - model_points(q - dq, u)) / (2 * dq[k])
            J[:, k] = -(n * dx).sum(-1)
        return J


def scipy_fit(data: np.ndarray, q0: np.ndarray) -> tuple[np.ndarray, int]:
    from scipy.optimize import least_squares

    a2 = q0[4]
    lower = [-np.inf, -np.inf, -np.inf, 1e-6, 1e-6, 0.1, -0.9, -np.inf, -1.5 * a2, -1.5 * a2]
    upper = [np.inf, np.inf, np.inf, np.inf, np.inf, 2.0, 0.9, np.inf, 1.5 * a2, 1.5 * a2]
    q0 = np.clip(q0, np.array(lower) + 1e-9, np.array(upper) - 1e-9)
    prob = ScipyProblem(data)
    res = least_squares(prob.fun, q0, jac=prob.jac, bounds=(lower, upper), method="trf", x_scale="jac",
                        ftol=1e-6, xtol=1e-6, gtol=1e-8, max_nfev=400)
    return res.x, int(res.nfev)


def to_vector(p: PartParams, i: int) -> np.ndarray:
    s, d = p.shape, p.deformation
    return np.array([float(p.pose.translation[i, 0]), float(p.pose.translation[i, 1]), float(p.pose.rotation[i]),
                     float(s.a0[i] * s.a1[i]), float(s.a0[i] * s.a2[i]), float(s.eps[i]), float(d.taper[i]),
                     float(d.b0[i]), float(d.b1[i]), float(d.b2[i])])


def from_vectors(qs: list[np.ndarray], dtype=torch.float64) -> PartParams:
    q = torch.as_tensor(np.stack(qs), dtype=dtype)
    b1, b2 = torch.minimum(q[:, 8], q[:, 9]), torch.maximum(q[:, 8], q[:, 9])
    one = torch.ones_like(q[:, 0])
    return PartParams(Pose(q[:, :2].contiguous(), q[:, 2].contiguous()),
                      Shape(one, q[:, 3].contiguous(), q[:, 4].contiguous(), None, q[:, 5].contiguous()),
                      GlobalDeformation(q[:, 6].contiguous(), q[:, 7].contiguous(), b1, b2), None)


def check_port(seed: int = 0) -> float:
    """Max |numpy port - torch part_points| over random bent, tapered models (pixels)."""
    p = true_params(4, seed=seed)
    p = p._replace(deformation=p.deformation._replace(taper=torch.tensor([0.0, 0.2, -0.3, 0.1], dtype=torch.float64)))
    u = torch.rand(4, 300, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 * math.pi - math.pi
    ref = part_points(p, u).numpy()
    return max(float(np.abs(model_points(to_vector(p, i), u[i].numpy()) - ref[i]).max()) for i in range(4))


# --------------------------------------------------------------------------- runs


def run_torch(data: torch.Tensor, **options) -> tuple[float, PartParams, torch.Tensor]:
    t0 = time.perf_counter()
    res = fit_part(data, **options)
    return time.perf_counter() - t0, res.params, res.iterations


def run_scipy(data: torch.Tensor) -> tuple[float, PartParams, np.ndarray]:
    t0 = time.perf_counter()
    qs, nfev = [], []
    for i in range(data.shape[0]):
        p0 = init_from_moments(data[i:i + 1])
        q, n = scipy_fit(data[i].numpy(), to_vector(p0, 0))
        qs.append(q)
        nfev.append(n)
    return time.perf_counter() - t0, from_vectors(qs, data.dtype), np.array(nfev)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="B in 1, 4, 16 with 200 points")
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="batch sizes (default 1 4 16 64 256)")
    ap.add_argument("--points", type=int, default=None, help="points per contour (default 500)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-exact", action="store_true", help="skip the torch_exact (search='segment') rows")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out" / "bench_fit.csv")
    args = ap.parse_args(argv)
    sizes = args.sizes or ([1, 4, 16] if args.quick else [1, 4, 16, 64, 256])
    N = args.points or (200 if args.quick else 500)
    torch.set_num_threads(args.threads)

    err = check_port()
    print(f"numpy port vs torch PartModel: max |diff| = {err:.2e} px")
    if err > 1e-6:
        print("numpy port disagrees with the torch model", file=sys.stderr)
        return 1
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); numpy {np.__version__}; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; load {os.getloadavg()[0]:.2f}")
    # warm-up: one-time costs (imports, forward-AD decompositions) out of the timings
    warm, _ = make_data(2, 50, seed=999)
    fit_part(warm, max_iter=3)
    run_scipy(warm[:1])

    methods = [("torch", {}), ("torch_exact", {"search": "segment"})]
    if args.no_exact:
        methods = methods[:1]
    rows = []
    for B in sizes:
        data, p_true = make_data(B, N, seed=args.seed + B)
        ref = rms_error(p_true, data)
        results = {}
        for name, opts in methods:
            secs, params, iters = run_torch(data, **opts)
            results[name] = (secs, params, iters.double().mean().item())
        secs, params, nfev = run_scipy(data)
        results["scipy"] = (secs, params, float(nfev.mean()))
        base = results["scipy"][0]
        for name, (secs, params, it) in results.items():
            rel = (rms_error(params, data) / ref).numpy()
            rows.append(dict(B=B, N=N, method=name, seconds=round(secs, 4), items_per_s=round(B / secs, 3),
                             speedup_vs_scipy=round(base / secs, 3), rms_rel_mean=round(float(rel.mean()), 5),
                             rms_rel_median=round(float(np.median(rel)), 5), rms_rel_max=round(float(rel.max()), 5),
                             rms_px_mean=round(float((rel * ref.numpy()).mean()), 4),
                             iterations_mean=round(it, 2), threads=torch.get_num_threads()))
            r = rows[-1]
            print(f"B={B:4d} {name:12s} {r['seconds']:9.3f} s {r['items_per_s']:9.2f} items/s  "
                  f"x{r['speedup_vs_scipy']:6.2f} vs scipy  rms/true mean {r['rms_rel_mean']:.4f} "
                  f"max {r['rms_rel_max']:.4f}  iters/nfev {it:.1f}", flush=True)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, args.out)

    print()
    print(f"{'B':>4} {'method':12} {'items/s':>10} {'speedup':>8} {'rms/true':>9} {'rms max':>8} {'rms px':>7}")
    for r in rows:
        print(f"{r['B']:4d} {r['method']:12} {r['items_per_s']:10.2f} {r['speedup_vs_scipy']:8.2f} "
              f"{r['rms_rel_mean']:9.4f} {r['rms_rel_max']:8.4f} {r['rms_px_mean']:7.3f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
