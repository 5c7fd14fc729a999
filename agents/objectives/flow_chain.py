"""The noisy Euler chain of the anchor flow: a Gaussian policy over the whole K-step chain (policy-gradient tuning).

In normalised joint space (agents.flow), with t_k = k/K, Δ = 1/K and the interior anchors I = {1, …, N−2}:

    x_0        x_0[I] ~ N(0, I); endpoints = normalised q_s / q_g (clean, t = 1)
    mean       μ_k = x_k + Δ û_θ(x_k, t_k)                          (agents.flow.euler_step; endpoints re-pinned)
    step       x_{k+1}[I] = μ_k[I] + σ_k ε_k,  ε_k ~ N(0, I);       endpoints pinned, never noised
    log π      Σ_{k: σ_k > 0} Σ_{i ∈ I, j} log N(x_{k+1,ij}; μ_{k,ij}, σ_k²)      (nats)
    action     A = clamp(unnormalize(x_K), JOINT_LIMITS), A[:, 0] = q_s, A[:, −1] = q_g exactly

log N(x_0; 0, I) does not depend on θ and is left out. A step with σ_k = 0 is deterministic (a Dirac, no density):
it adds nothing to log π, so e.g. σ = (0.1, 0) injects noise only at step 0 and outputs â_θ(x_{1/2}) itself
(reference rl-finetuning §1.5). σ = 0 everywhere reproduces agents.flow.sample_anchors' chain exactly (the action
then differs only by the clip). Noise is plain i.i.d. Gaussian (no truncation), so log π is the exact density of the
stored chain; the action is clipped to the real joint limits afterwards, and log π is that of the pre-clip chain
(reference §4.3). Bounded noise: every σ_k ∈ [0, 1] (normalised units; the reference recommends 0.05–0.2, ReinFlow
reports collapse above 0.5).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from agents.flow import euler_step, gaussian_noise, pin_endpoints
from raft_gym.robot import JOINT_LIMITS, check_q, normalize_joints, unnormalize_joints
from raft_gym.validate import check_fraction, check_int



def check_sigma(sigma: float | Sequence[float], num_steps: int) -> tuple[float, ...]:
    """Per-step noise scales (σ_0, …, σ_{K−1}) from one float or K floats, each in [0, 1]."""
    check_int("num_steps", num_steps, 1)
    values = (sigma,) * num_steps if isinstance(sigma, (int, float)) else tuple(sigma)
    if len(values) != num_steps:
        raise ValueError(f"sigma needs one value per step ({num_steps}), got {len(values)}")
    for s in values:
        check_fraction("sigma", s, open_low=False)
    return tuple(float(s) for s in values)


def num_stochastic_dims(num_anchors: int, sigma: Sequence[float]) -> int:
    """Number of Gaussian dimensions in log π: (steps with σ_k > 0) × (N − 2) interior anchors × 7 joints."""
    return sum(s > 0 for s in sigma) * (num_anchors - 2) * 7


def check_chain(chain: torch.Tensor, batch: int | None = None) -> torch.Tensor:
    """Validate a normalised chain (B, K+1, N, 7), K ≥ 1, N ≥ 3 (at least one interior anchor)."""
    if not isinstance(chain, torch.Tensor) or not chain.is_floating_point():
        raise ValueError("chain must be a floating torch.Tensor of shape (B, K+1, N, 7)")
    if chain.ndim != 4 or chain.shape[1] < 2 or chain.shape[2] < 3 or chain.shape[3] != 7:
        raise ValueError(f"chain must have shape (B, K+1 >= 2, N >= 3, 7), got {tuple(chain.shape)}")
    if batch is not None and chain.shape[0] != batch:
        raise ValueError(f"chain must have batch size {batch}, got {chain.shape[0]}")
    if not torch.isfinite(chain).all():
        raise ValueError("chain contains NaN or inf")
    return chain


def step_means(model, feature: torch.Tensor, chain: torch.Tensor, eps: float = 0.05) -> torch.Tensor:
    """μ_k = x_k + Δ û_θ(x_k, t_k) for k = 0 … K−1, (B, K, N, 7), from the stored states in one batched network call.

    Differentiable with respect to the model (and ``feature`` (B, F), which is repeated K times).
    """
    check_chain(chain, feature.shape[0])
    batch, k1, n, _ = chain.shape
    k = k1 - 1
    x = chain[:, :k].reshape(batch * k, n, 7)
    t = (torch.arange(k, device=chain.device, dtype=chain.dtype) / k).repeat(batch)
    means = euler_step(model, feature.repeat_interleave(k, dim=0), x, t, 1.0 / k, eps)
    return means.reshape(batch, k, n, 7)


def gaussian_log_prob(chain: torch.Tensor, means: torch.Tensor, sigma: Sequence[float]) -> torch.Tensor:
    """log π (B,): Σ over steps with σ_k > 0 and interior anchors × joints of log N(x_{k+1}; μ_k, σ_k²) (nats)."""
    k = chain.shape[1] - 1
    if means.shape != (chain.shape[0], k, *chain.shape[2:]):
        raise ValueError(f"means must be (B, K, N, 7) = {(chain.shape[0], k, *chain.shape[2:])}, "
                         f"got {tuple(means.shape)}")
    out = chain.new_zeros(chain.shape[0])
    for step, s in enumerate(sigma):
        if s > 0:
            z = (chain[:, step + 1, 1:-1] - means[:, step, 1:-1]) / s
            out = out + (-0.5 * z.square() - math.log(s) - 0.5 * math.log(2 * math.pi)).sum((-1, -2))
    return out


def chain_log_prob(model, feature: torch.Tensor, chain: torch.Tensor, sigma: Sequence[float],
                   eps: float = 0.05) -> torch.Tensor:
    """log π_θ(chain | c) (B,) of stored chains (B, K+1, N, 7) under the current model; differentiable."""
    sigma = check_sigma(sigma, chain.shape[1] - 1)
    return gaussian_log_prob(chain, step_means(model, feature, chain, eps), sigma)


def gaussian_kl(means: torch.Tensor, ref_means: torch.Tensor, sigma: Sequence[float]) -> torch.Tensor:
    """Σ_{k: σ_k > 0} Σ_{interior, joints} KL(N(μ_k, σ_k²) ‖ N(μ_ref,k, σ_k²)) = (μ − μ_ref)² / (2σ_k²), (B,)."""
    out = means.new_zeros(means.shape[0])
    for step, s in enumerate(sigma):
        if s > 0:
            out = out + (means[:, step, 1:-1] - ref_means[:, step, 1:-1]).square().sum((-1, -2)) / (2 * s * s)
    return out


@torch.no_grad()
def sample_noisy_chain(model, feature: torch.Tensor, q_start: torch.Tensor, q_goal: torch.Tensor,
                       sigma: float | Sequence[float], num_steps: int = 2, generator: torch.Generator | None = None,
                       num_anchors: int | None = None, eps: float = 0.05
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sample the noisy chain; returns (anchors (B, N, 7) radians, chain (B, K+1, N, 7) normalised, log π (B,)).

    Draws from ``generator`` (on its own device, see agents.flow.gaussian_noise): x_0 (B, N, 7) first (the same
    draw as agents.flow.sample_anchors, so σ = 0 gives its anchors), then ε_k (B, N−2, 7) for each step with
    σ_k > 0. The chain holds the pre-clip states (what log π is the density of); ``anchors`` are the clipped
    action with the endpoints copied bitwise from q_start / q_goal, in q_start's dtype. N comes from
    ``num_anchors`` or ``model.cfg.num_anchors``; the chain is computed in feature's dtype and device.
    """
    sigma = check_sigma(sigma, num_steps)
    check_q(q_start, "q_start")
    check_q(q_goal, "q_goal")
    if q_start.ndim != 2 or q_goal.shape != q_start.shape:
        raise ValueError(f"q_start and q_goal must both be (B, 7), got {tuple(q_start.shape)}, {tuple(q_goal.shape)}")
    batch = q_start.shape[0]
    if not isinstance(feature, torch.Tensor) or feature.ndim != 2 or feature.shape[0] != batch:
        raise ValueError(f"feature must be (B={batch}, F), got {getattr(feature, 'shape', type(feature))}")
    if num_anchors is None:
        num_anchors = getattr(getattr(model, "cfg", None), "num_anchors", None)
    if isinstance(num_anchors, bool) or not isinstance(num_anchors, int) or num_anchors < 3:
        raise ValueError(f"num_anchors must be an int >= 3 (pass it or a model with cfg), got {num_anchors!r}")
    dtype, device = feature.dtype, feature.device
    x = pin_endpoints(gaussian_noise((batch, num_anchors, 7), generator, device, dtype),
                      normalize_joints(q_start).to(device, dtype), normalize_joints(q_goal).to(device, dtype))
    chain, means = [x], []
    for k, s in enumerate(sigma):
        t = torch.full((batch,), k / num_steps, device=device, dtype=dtype)
        mean = euler_step(model, feature, x, t, 1.0 / num_steps, eps)
        x = mean
        if s > 0:
            noise = gaussian_noise((batch, num_anchors - 2, 7), generator, device, dtype)
            x = torch.cat([mean[:, :1], mean[:, 1:-1] + s * noise, mean[:, -1:]], dim=1)
        means.append(mean)
        chain.append(x)
    chain_t = torch.stack(chain, dim=1)
    log_prob = gaussian_log_prob(chain_t, torch.stack(means, dim=1), sigma)
    lim = JOINT_LIMITS.to(q_start.device, q_start.dtype)
    action = torch.clamp(unnormalize_joints(x.to(q_start.device, q_start.dtype)), lim[:, 0], lim[:, 1])
    return pin_endpoints(action, q_start, q_goal), chain_t, log_prob
