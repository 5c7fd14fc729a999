"""Anchor-level flow matching: the probability path and the Euler sampler (paper §"Anchor-Level Flow Matching").

Notation (paper): anchors A = [a_1 … a_N] (N, 7), a_1 = q_s, a_N = q_g. The flow lives in normalised joint space
x = normalize_joints(A) ∈ [-1, 1] (real JOINT_LIMITS); noise A^(0) ~ N(0, I) there, data A^(1) the expert anchors.

    path       A^(t) = (1 − t) A^(0) + t A^(1)                  (interior anchors, one t per sample)
    endpoints  t_1 = t_N = 1, A_1^(t) = q_s, A_N^(t) = q_g      (inpainting: always clean)
    target     u = A^(1) − A^(0)                                (zero at the two endpoints)
    network    Â^(1) = f_θ(A^(t), c, t)                          (x1-prediction, per-anchor t)
    velocity   û = (Â^(1) − A^(t)) / max(1 − t, ε)              (clipped denominator, ε = 0.05 as in JiT)

Shapes: x (B, N, 7), per-anchor time t (B, N), interior time (B,). Everything follows the input tensors' device and
dtype. Random draws use an optional ``torch.Generator`` on its own device and are then moved to the target device,
so a CPU generator gives the same numbers on CPU and CUDA and its state can be checkpointed.
"""
from __future__ import annotations

import torch

from raft_gym.robot import check_q, normalize_joints, unnormalize_joints
from raft_gym.validate import check_choice, check_int, check_number, check_positive

TIME_DISTRIBUTIONS = ("uniform", "logit_normal")
LOGIT_NORMAL_MEAN = -0.8  # JiT (Li & He 2025) P_mean: t = sigmoid(N(μ, σ²)), biased towards noise (t = 1 is data)
LOGIT_NORMAL_STD = 0.8  # JiT P_std


def check_anchors(x: torch.Tensor, name: str = "anchors") -> torch.Tensor:
    """Validate an anchor tensor (B, N, 7), N >= 2, floating and finite; ValueError naming ``name`` otherwise."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    check_q(x, name)
    if x.ndim != 3 or x.shape[1] < 2:
        raise ValueError(f"{name} must have shape (B, N, 7) with N >= 2, got {tuple(x.shape)}")
    return x


def _check_time(t: torch.Tensor, shape: tuple, name: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor) or not t.is_floating_point():
        raise ValueError(f"{name} must be a floating torch.Tensor")
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(t.shape)}")
    if not torch.isfinite(t).all() or (t < 0).any() or (t > 1).any():
        raise ValueError(f"{name} must be finite and in [0, 1]")
    return t


def gaussian_noise(shape, generator: torch.Generator | None = None, device=None,
                   dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """N(0, I) of ``shape``, drawn on the generator's device, returned on ``device`` in ``dtype``."""
    src = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=src, dtype=dtype).to(device)


def sample_flow_time(batch: int, generator: torch.Generator | None = None, distribution: str = "uniform", *,
                     logit_mean: float = LOGIT_NORMAL_MEAN, logit_std: float = LOGIT_NORMAL_STD,
                     device=None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Interior flow times t (batch,).

    "uniform": t ~ U[0, 1) (the paper's expectation over t does not name a density; this is the default).
    "logit_normal": t = sigmoid(z), z ~ N(logit_mean, logit_std²); defaults μ = −0.8, σ = 0.8 are the JiT
    (Li & He 2025, x1-prediction) values, with the same convention t = 1 ⇔ data (mean t ≈ 0.32).
    """
    check_choice("distribution", distribution, TIME_DISTRIBUTIONS)
    check_int("batch", batch, 1)
    src = generator.device if generator is not None else device
    if distribution == "uniform":
        return torch.rand(batch, generator=generator, device=src, dtype=dtype).to(device)
    check_number("logit_mean", logit_mean)
    check_positive("logit_std", logit_std)
    z = torch.randn(batch, generator=generator, device=src, dtype=dtype) * logit_std + logit_mean
    return torch.sigmoid(z).to(device)


def anchor_times(t_interior: torch.Tensor, num_anchors: int) -> torch.Tensor:
    """Per-anchor times (B, N): t for the interior anchors, 1 for the two endpoints (held clean)."""
    t = t_interior[:, None].expand(-1, num_anchors).clone()
    t[:, 0] = 1
    t[:, -1] = 1
    return t


def pin_endpoints(x: torch.Tensor, x_start: torch.Tensor, x_goal: torch.Tensor) -> torch.Tensor:
    """x with anchor 0 replaced by x_start (B, 7) and anchor N−1 by x_goal (B, 7) (out of place, exact copies)."""
    return torch.cat([x_start[:, None], x[:, 1:-1], x_goal[:, None]], dim=1)


def noisy_anchors(x1: torch.Tensor, x0: torch.Tensor, t_interior: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A^(t) = (1 − t) A^(0) + t A^(1) on the interior anchors; endpoints are exactly A^(1) at t = 1.

    x1, x0 (B, N, 7) normalised; t_interior (B,) in [0, 1]. Returns x_t (B, N, 7) and per-anchor t (B, N).
    """
    check_anchors(x1, "x1")
    check_anchors(x0, "x0")
    if x0.shape != x1.shape:
        raise ValueError(f"x0 shape {tuple(x0.shape)} != x1 shape {tuple(x1.shape)}")
    _check_time(t_interior, x1.shape[:1], "t_interior")
    t = anchor_times(t_interior, x1.shape[1])
    x_t = (1 - t[..., None]) * x0 + t[..., None] * x1
    return pin_endpoints(x_t, x1[:, 0], x1[:, -1]), t


def velocity(x1_hat: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor, eps: float = 0.05) -> torch.Tensor:
    """û = (Â^(1) − A^(t)) / max(1 − t, ε); x1_hat, x_t (..., N, 7), per-anchor t (..., N)."""
    check_positive("eps", eps)
    return (x1_hat - x_t) / (1 - t).clamp(min=eps)[..., None]


def euler_step(model, feature: torch.Tensor, x: torch.Tensor, t_interior: torch.Tensor, dt: float,
               eps: float = 0.05) -> torch.Tensor:
    """One explicit Euler step x + dt · û(x, t) with the endpoints re-pinned to x's (clean) endpoints.

    x (B, N, 7) with clean endpoints, t_interior (B,). Differentiable (the fine-tuning objectives call it with grad
    to get the chain's step means μ_θ(x_k, t_k)).
    """
    t = anchor_times(t_interior, x.shape[1])
    x_next = x + dt * velocity(model(x, t, feature), x, t, eps)
    return pin_endpoints(x_next, x[:, 0], x[:, -1])


@torch.no_grad()
def sample_anchors(model, feature: torch.Tensor, q_start: torch.Tensor, q_goal: torch.Tensor, num_steps: int = 2,
                   generator: torch.Generator | None = None, noise: torch.Tensor | None = None, eps: float = 0.05,
                   num_anchors: int | None = None, return_chain: bool = False):
    """Anchors A (B, N, 7) in radians by explicit Euler from t = 0 to 1 in ``num_steps`` equal steps.

    x_0 = noise (B, N, 7) (given, or N(0, I) from ``generator``) with the endpoints replaced by the normalised
    q_start / q_goal (B, 7); x_{k+1} = x_k + (1/K) û(x_k, k/K), endpoints re-pinned after every step. The last step
    starts at t = 1 − 1/K with 1 − t = 1/K ≥ ε whenever K ≤ 1/ε, so it lands on the prediction Â^(1)(x_{K−1})
    itself (up to rounding): with K = 2, x_{1/2} = ½ x_0 + ½ Â^(1)(x_0, 0) and x_1 = Â^(1)(x_{1/2}, ½).
    A[:, 0] and A[:, −1] are copies of q_start and q_goal (bitwise, no round trip through normalisation); the output
    has q_start's dtype, the chain is computed in feature's dtype.

    N comes from ``noise``, else ``num_anchors``, else ``model.cfg.num_anchors``. With ``return_chain`` it also
    returns the normalised chain (B, K+1, N, 7) = [x_0, x_{1/K}, …, x_1] (clean endpoints in every state; these
    are exactly the network inputs, plus the final state).
    """
    check_q(q_start, "q_start")
    check_q(q_goal, "q_goal")
    if q_start.ndim != 2 or q_goal.shape != q_start.shape:
        raise ValueError(f"q_start and q_goal must both be (B, 7), got {tuple(q_start.shape)}, {tuple(q_goal.shape)}")
    batch = q_start.shape[0]
    if feature.ndim != 2 or feature.shape[0] != batch:
        raise ValueError(f"feature must be (B, F) with B = {batch}, got {tuple(feature.shape)}")
    check_int("num_steps", num_steps, 1)
    dtype, device = feature.dtype, feature.device
    if noise is None:
        if num_anchors is None:
            num_anchors = getattr(getattr(model, "cfg", None), "num_anchors", None)
        if num_anchors is None or num_anchors < 2:
            raise ValueError(f"num_anchors must be >= 2 (pass noise, num_anchors or a model with cfg), got {num_anchors}")
        noise = gaussian_noise((batch, num_anchors, 7), generator, device, dtype)
    elif noise.shape[:1] != (batch,) or noise.ndim != 3 or noise.shape[-1] != 7:
        raise ValueError(f"noise must be (B={batch}, N, 7), got {tuple(noise.shape)}")
    check_anchors(noise, "noise")
    x = pin_endpoints(noise.to(device, dtype), normalize_joints(q_start).to(device, dtype),
                      normalize_joints(q_goal).to(device, dtype))
    chain = [x]
    for k in range(num_steps):
        t = torch.full((batch,), k / num_steps, device=device, dtype=dtype)
        x = euler_step(model, feature, x, t, 1.0 / num_steps, eps)
        chain.append(x)
    anchors = pin_endpoints(unnormalize_joints(x.to(q_start.device, q_start.dtype)), q_start, q_goal)
    return (anchors, torch.stack(chain, dim=1)) if return_chain else anchors
