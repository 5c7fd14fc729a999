"""The reconstruction operator S (anchors → dense trajectory) and its inverse for training data.

**Spline.** ``interpolate`` fits the C² cubic spline τ : [0, 1] → R^D through N anchors a_0 … a_{N−1} at the
uniform knots t_i = i / (N − 1) and samples it at H uniform parameters t_h = h / (H − 1). The paper says only
"a cubic spline that passes through the anchors"; it is silent on the knots and the boundary condition, so we
choose:

- *Uniform knots*, because the anchors are uniform-arc-length samples of the expert path
  (:func:`subsample_arc_length`), so i / (N − 1) is their normalised arc-length coordinate: uniform knots are
  the arc-length (≈ chord-length) parametrisation of the data the model is trained on.
- The *natural* boundary condition τ''(0) = τ''(1) = 0, because it needs no extra data (the paper pins only the
  end configurations, not end velocities), it is the minimum-curvature interpolant (it minimises ∫‖τ''‖²), and
  with N = 2 it reduces to the straight line.

On segment i (u = t (N − 1) ∈ [i, i + 1], s = u − i), with g_i = h² τ''(t_i) / 6 and h = 1 / (N − 1),

    τ(t) = (1 − s) a_i + s a_{i+1} + ((1 − s)³ − (1 − s)) g_i + (s³ − s) g_{i+1},

and the C² conditions give g_0 = g_{N−1} = 0, g_{i−1} + 4 g_i + g_{i+1} = a_{i−1} − 2 a_i + a_{i+1}. The
tridiagonal system is solved once per N as an (N × N) matrix G (g = G a), so the spline is linear in the anchors:
``interpolate(A, H) = W_H @ A`` with a cached (H, N) weight matrix per (N, H, dtype, device). It is therefore
batched over any leading dims, differentiable in the anchors, and runs on whatever device the anchors live on.
When (H − 1) is a multiple of (N − 1) every anchor is a waypoint, reproduced bit-exactly (its weight row is a
unit vector); for any H the curve passes through every anchor.

**Subsampling.** ``subsample_arc_length`` maps a dense trajectory to N anchors at uniform joint-space arc length
along its piecewise-linear interpolant, keeping both endpoints exactly (how training anchors A⁽¹⁾ are made).
"""
from __future__ import annotations

from functools import lru_cache

import torch
from raft_gym.validate import check_int

__all__ = ["interpolate", "evaluate", "spline_weights", "subsample_arc_length"]


def _check_points(x: torch.Tensor, name: str, count_name: str) -> torch.Tensor:
    """Validate a (..., M, D) floating, finite tensor with M ≥ 2."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 2:
        raise ValueError(f"{name} must have shape (..., {count_name}, D), got {tuple(x.shape)}")
    if x.shape[-2] < 2:
        raise ValueError(f"{name} needs at least 2 points along dim -2 ({count_name} ≥ 2), got {x.shape[-2]}")
    if x.shape[-1] < 1:
        raise ValueError(f"{name} must have D ≥ 1 coordinates, got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor, got dtype {x.dtype}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x


@lru_cache(maxsize=64)
def _curvature_matrix(num_anchors: int) -> torch.Tensor:
    """G (N, N) float64 with g = G a: g_i = h² τ''(t_i) / 6 of the natural spline, rows 0 and N−1 zero.

    Cached, so always built as a normal tensor (a first call under ``torch.inference_mode()`` would otherwise
    cache an inference tensor that later autograd calls cannot use)."""
    with torch.inference_mode(False):
        return _build_curvature_matrix(num_anchors)


def _build_curvature_matrix(n: int) -> torch.Tensor:
    g = torch.zeros(n, n, dtype=torch.float64)
    if n > 2:
        m = n - 2
        k = 4 * torch.eye(m, dtype=torch.float64)
        k += torch.diag(torch.ones(m - 1, dtype=torch.float64), 1) + torch.diag(torch.ones(m - 1, dtype=torch.float64), -1)
        d = torch.zeros(m, n, dtype=torch.float64)  # second differences a_{i-1} - 2 a_i + a_{i+1}
        rows = torch.arange(m)
        d[rows, rows], d[rows, rows + 1], d[rows, rows + 2] = 1.0, -2.0, 1.0
        g[1:-1] = torch.linalg.solve(k, d)
    return g


def _weights_at(u: torch.Tensor, num_anchors: int) -> torch.Tensor:
    """(T, N) spline weights at knot coordinates u = t (N − 1) ∈ [0, N − 1], in u's dtype and device."""
    n = num_anchors
    seg = torch.clamp(torch.floor(u).long(), 0, n - 2)
    s = u - seg.to(u.dtype)
    r = 1 - s
    rows = torch.arange(u.shape[0], device=u.device)
    lin = torch.zeros(u.shape[0], n, dtype=u.dtype, device=u.device)
    lin[rows, seg] = r
    lin[rows, seg + 1] = s
    curv = torch.zeros_like(lin)
    curv[rows, seg] = r ** 3 - r
    curv[rows, seg + 1] = s ** 3 - s
    return lin + curv @ _curvature_matrix(n).to(dtype=u.dtype, device=u.device)


@lru_cache(maxsize=128)
def _grid_weights(num_anchors: int, num_waypoints: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Cached W_H (H, N) at t_h = h / (H − 1); built in float64, then cast; a normal tensor even when first
    built under ``torch.inference_mode()`` (see :func:`_curvature_matrix`)."""
    with torch.inference_mode(False):
        steps = torch.arange(num_waypoints, dtype=torch.float64)
        # u_h = h (N − 1) / (H − 1): an exact integer whenever (H − 1) divides h (N − 1), so anchor rows are unit vectors.
        u = steps * (num_anchors - 1) / (num_waypoints - 1)
        return _weights_at(u, num_anchors).to(dtype=dtype, device=device)


def spline_weights(num_anchors: int, num_waypoints: int, dtype: torch.dtype = torch.float64,
                   device: torch.device | str | None = None) -> torch.Tensor:
    """W (H, N) with ``interpolate(A, H) == W @ A``: the natural cubic spline on uniform knots, sampled at
    t_h = h / (H − 1). Rows sum to 1 (the spline reproduces constants). Returns a fresh copy."""
    num_anchors = check_int("num_anchors", num_anchors, 2)
    num_waypoints = check_int("num_waypoints", num_waypoints, 2)
    return _grid_weights(num_anchors, num_waypoints, dtype, torch.device(device or "cpu")).clone()


def interpolate(anchors: torch.Tensor, num_waypoints: int = 50) -> torch.Tensor:
    """Dense trajectory (..., H, D) of the natural cubic spline through ``anchors`` (..., N, D), N ≥ 2, at
    H = ``num_waypoints`` uniform parameters t_h = h / (H − 1) ∈ [0, 1]. Differentiable; N = 2 is the line."""
    _check_points(anchors, "anchors", "N")
    num_waypoints = check_int("num_waypoints", num_waypoints, 2)
    w = _grid_weights(anchors.shape[-2], num_waypoints, anchors.dtype, anchors.device)
    return torch.matmul(w, anchors)


def evaluate(anchors: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The same spline as :func:`interpolate` at arbitrary parameters ``t`` (T,) ∈ [0, 1] → (..., T, D).

    Differentiable in the anchors and in t. ``t`` is cast to the anchors' dtype and device."""
    _check_points(anchors, "anchors", "N")
    t = torch.as_tensor(t).to(dtype=anchors.dtype, device=anchors.device)
    if t.ndim != 1 or t.shape[0] < 1:
        raise ValueError(f"t must be a non-empty 1-D tensor of parameters, got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all() or (t < 0).any() or (t > 1).any():
        raise ValueError("t must be finite and lie in [0, 1]")
    return torch.matmul(_weights_at(t * (anchors.shape[-2] - 1), anchors.shape[-2]), anchors)


def subsample_arc_length(trajectory: torch.Tensor, num_anchors: int = 8) -> torch.Tensor:
    """N = ``num_anchors`` configurations (..., N, D) at uniform arc length along the piecewise-linear path
    through ``trajectory`` (..., H, D).

    With cumulative length s_k = Σ_{j≤k} ‖x_j − x_{j−1}‖ and total L = s_{H−1}, anchor j sits at arc length
    σ_j = j L / (N − 1) on the segment [x_k, x_{k+1}] with s_k ≤ σ_j ≤ s_{k+1} (the last such k, so zero-length
    segments are skipped), at x_k + (σ_j − s_k) / (s_{k+1} − s_k) (x_{k+1} − x_k). Anchors 0 and N − 1 are the
    endpoints, copied exactly. A stationary trajectory (L = 0) gives N copies of its point.
    """
    _check_points(trajectory, "trajectory", "H")
    num_anchors = check_int("num_anchors", num_anchors, 2)
    x = trajectory
    seg_len = torch.linalg.vector_norm(x[..., 1:, :] - x[..., :-1, :], dim=-1)  # (..., H−1)
    cum = torch.cat([torch.zeros_like(seg_len[..., :1]), torch.cumsum(seg_len, dim=-1)], dim=-1)  # (..., H)
    frac = torch.linspace(0, 1, num_anchors, dtype=x.dtype, device=x.device)
    sigma = cum[..., -1:] * frac  # (..., N)
    k = torch.searchsorted(cum.contiguous(), sigma.contiguous(), right=True) - 1
    k = k.clamp(0, x.shape[-2] - 2)
    s0 = torch.gather(cum, -1, k)
    length = torch.gather(seg_len, -1, k)
    positive = length > 0
    alpha = torch.where(positive, (sigma - s0) / torch.where(positive, length, torch.ones_like(length)), 0.0)
    alpha = alpha.clamp(0, 1)[..., None]
    idx = k[..., None].expand(*k.shape, x.shape[-1])
    lo = torch.gather(x, -2, idx)
    hi = torch.gather(x, -2, idx + 1)
    out = lo + alpha * (hi - lo)
    return torch.cat([x[..., :1, :], out[..., 1:-1, :], x[..., -1:, :]], dim=-2)
