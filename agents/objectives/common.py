"""The math the objectives share (TorchRL's ``objectives/common.py`` role): the flow-matching error of an anchor
sequence, its likelihood surrogate with shared noise, group-relative advantages, frozen references and input checks.

**Flow-matching error** (paper eqs. fm, jac; agents.flow for the path). For normalised clean anchors x1 (B, N, 7),
noise x0 and interior times t (B,), the network's velocity error per anchor is e_i = û_i − u_i with u = x1 − x0 on
the interior and 0 at the two clean endpoints (:func:`velocity_errors`); ||e_i||² (summed over the joints) is the
L_FM integrand and ||J(a_i) D e_i||² the L_KIN one (:func:`kinematic_errors`, J the right_gripper Jacobian at the
ground-truth anchor, D the joint half-ranges). :func:`flow_matching_terms` is the expert loss L_FM + λ L_KIN on
fresh draws (what pretraining and the fine-tuning anchor term minimise).

**Likelihood surrogate** (reference rl-finetuning §0, §1.1, §1.6): ℓ_θ(A; t, x0) = mean over the interior anchors
of ||e_i||² is the per-sample −ELBO estimate (up to constants and weighting) that DPO and RWR use in place of
−log π_θ(A). :func:`shared_draws` draws M × B pairs (x0, t) from one generator (x0 first, then t), and
:func:`surrogate_nll` averages ℓ_θ over the M draws, so several evaluations (policy / reference, winner / loser)
can share them exactly and their noise cancels in differences.

**Encoding.** :func:`encode_clouds` encodes each run of identical consecutive clouds once (a group's G samples
share their problem's cloud): the encoder is deterministic, so the features are those of encoding every row (up to
the batch-size-dependent rounding of the matmuls), at 1 / G of the cost — the encoder is most of a step.

**Groups.** :func:`group_advantages` z_b = (r_b − mean_g r) / (std_g r + δ) (population std within each problem's
group; singleton groups get 0), the baseline of RWR's weights and the policy gradient's advantage.
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase

from agents.flow import check_anchors, gaussian_noise, noisy_anchors, pin_endpoints, sample_flow_time, velocity
from raft_gym.robot import JOINT_LIMITS, jacobian, unnormalize_joints
from raft_gym.validate import check_positive

__all__ = ["frozen_copy", "read_inputs", "check_points", "check_rewards", "group_mean", "group_advantages",
           "velocity_errors", "kinematic_errors", "anchor_mean", "interior_mask", "shared_draws", "surrogate_nll",
           "flow_matching_terms", "encode_clouds"]


# ---------------------------------------------------------------------------------------------- modules and inputs
def frozen_copy(model: torch.nn.Module) -> torch.nn.Module:
    """A deep copy of ``model`` with every parameter's ``requires_grad`` False, in eval mode."""
    return copy.deepcopy(model).requires_grad_(False).eval()


def read_inputs(tensordict: TensorDictBase, keys: list) -> list:
    """The entries ``keys`` of ``tensordict``, in order; KeyError naming the first one missing."""
    values = [tensordict.get(k, None) for k in keys]
    for key, value in zip(keys, values):
        if value is None:
            raise KeyError(f"input tensordict has no {key!r} entry (see set_keys)")
    return values


def encode_clouds(model, points: torch.Tensor) -> torch.Tensor:
    """``model.encode`` features (B, F) of ``points`` (B, P, 4), each run of identical consecutive rows encoded
    once (module docstring) and its feature repeated along the run."""
    if len(points) < 2:
        return model.encode(points)
    first = torch.ones(len(points), dtype=torch.bool, device=points.device)
    first[1:] = (points[1:] != points[:-1]).flatten(1).any(1)
    if first.all():
        return model.encode(points)
    return model.encode(points[first])[first.cumsum(0) - 1]


def check_points(points: torch.Tensor, batch: int) -> None:
    """points: a finite floating tensor (B, P, 4)."""
    if not isinstance(points, torch.Tensor) or not points.is_floating_point():
        raise ValueError("points must be a floating torch.Tensor of shape (B, P, 4)")
    if points.ndim != 3 or points.shape[-1] != 4 or points.shape[0] != batch:
        raise ValueError(f"points must have shape (B={batch}, P, 4), got {tuple(points.shape)}")
    if not torch.isfinite(points).all():
        raise ValueError("points contains NaN or inf")


def check_rewards(reward: torch.Tensor, group: torch.Tensor, batch: int | None = None) -> None:
    """reward: finite floating (B,); group: integer (B,) problem ids."""
    if not isinstance(reward, torch.Tensor) or not reward.is_floating_point() or reward.ndim != 1:
        raise ValueError(f"reward must be a floating tensor of shape (B,), got {getattr(reward, 'shape', reward)}")
    if batch is not None and reward.shape[0] != batch:
        raise ValueError(f"reward must have shape ({batch},), got {tuple(reward.shape)}")
    if not torch.isfinite(reward).all():
        raise ValueError("reward contains NaN or inf")
    if (not isinstance(group, torch.Tensor) or group.dtype.is_floating_point or group.dtype == torch.bool
            or group.is_complex() or group.shape != reward.shape):
        raise ValueError(f"group must be an integer tensor of shape {tuple(reward.shape)}, "
                         f"got {getattr(group, 'dtype', type(group))} {tuple(getattr(group, 'shape', ()))}")


# ---------------------------------------------------------------------------------------------- groups
def group_mean(values: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """(B,) mean of ``values`` (B,) over the members of each sample's group."""
    _, inverse, counts = torch.unique(group, return_inverse=True, return_counts=True)
    sums = values.new_zeros(counts.numel()).index_add_(0, inverse, values)
    return (sums / counts.to(values.dtype))[inverse]


def group_advantages(reward: torch.Tensor, group: torch.Tensor, std_eps: float = 1e-2) -> torch.Tensor:
    """A_b = (r_b − mean_g r) / (std_g r + δ) (B,), population std within each group; singleton groups get 0."""
    check_rewards(reward, group)
    check_positive("std_eps", std_eps)
    centred = reward - group_mean(reward, group)
    return centred / (group_mean(centred.square(), group).sqrt() + std_eps)


# ---------------------------------------------------------------------------------------------- flow-matching error
def velocity_errors(model, feature: torch.Tensor, x1: torch.Tensor, x0: torch.Tensor, t_interior: torch.Tensor,
                    eps: float) -> torch.Tensor:
    """e = û − u (B, N, 7) at x_t = (1 − t) x0 + t x1 (clean endpoints), u zero at the endpoints; differentiable."""
    x_t, t = noisy_anchors(x1, x0, t_interior)
    u_hat = velocity(model(x_t, t, feature), x_t, t, eps)
    zero = torch.zeros_like(x1[:, 0])
    return u_hat - pin_endpoints(x1 - x0, zero, zero)


def kinematic_errors(errors: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """||J(a_i) D e_i||² (B, N): the velocity error in radians (D = joint half-ranges) mapped to an end-effector
    twist by the right_gripper Jacobian at the ground-truth anchor a_i = unnormalize(x1_i)."""
    lim = JOINT_LIMITS.to(dtype=x1.dtype, device=x1.device)
    e_rad = errors * (lim[:, 1] - lim[:, 0]) / 2
    j = jacobian(unnormalize_joints(x1))
    return (j @ e_rad[..., None]).squeeze(-1).square().sum(-1)


def anchor_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """(B,) Σ_i w_i v_i / Σ_i w_i of per-anchor values (B, N) with anchor weights (B, N) (a 0/1 mask as floats)."""
    return (values * weight).sum(-1) / weight.sum(-1)


def interior_mask(num_anchors: int, device=None) -> torch.Tensor:
    """(N,) bool, True on the interior anchors 1 … N−2 (the endpoints are the conditioning q_s / q_g)."""
    mask = torch.ones(num_anchors, dtype=torch.bool, device=device)
    mask[[0, -1]] = False
    return mask


# ---------------------------------------------------------------------------------------------- surrogate
def shared_draws(generator: torch.Generator, draws: int, batch: int, num_anchors: int, time_distribution: str,
                 device=None, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """M = ``draws`` Monte Carlo draws per sample: x0 (M, B, N, 7) ~ N(0, I), then t (M, B) from
    ``time_distribution`` (agents.flow.sample_flow_time), in that order from ``generator``."""
    x0 = gaussian_noise((draws * batch, num_anchors, 7), generator, device, dtype)
    t = sample_flow_time(draws * batch, generator, time_distribution, device=device, dtype=dtype)
    return x0.reshape(draws, batch, num_anchors, 7), t.reshape(draws, batch)


def surrogate_nll(model, feature: torch.Tensor, x1: torch.Tensor, x0: torch.Tensor, t: torch.Tensor,
                  eps: float) -> torch.Tensor:
    """(B,) ℓ_θ averaged over the M draws: for clean normalised anchors x1 (B, N ≥ 3, 7), the shared draws x0
    (M, B, N, 7) and t (M, B) (:func:`shared_draws`), the mean over the interior anchors of ||e_i||², then over m
    (module docstring). ``feature`` (B', F), B' dividing B, conditions row b of x1 on its row b mod B' (e.g. the
    winner and the loser rows of the same pairs: x1 = [winners; losers], feature of the pairs' contexts).
    Differentiable with respect to the model and ``feature``."""
    m, batch, n = x0.shape[:3]
    copies = m * (batch // feature.shape[0])
    fm = velocity_errors(model, feature.expand(copies, *feature.shape).reshape(-1, feature.shape[-1]),
                         x1.expand(m, batch, n, 7).reshape(-1, n, 7), x0.reshape(-1, n, 7), t.reshape(-1),
                         eps).square().sum(-1)
    weight = interior_mask(n, x1.device).to(x1.dtype).expand(m * batch, n)
    return anchor_mean(fm, weight).reshape(m, batch).mean(0)


def flow_matching_terms(model, feature: torch.Tensor, x1: torch.Tensor, generator: torch.Generator, *,
                        eps: float, time_distribution: str, use_kin: bool, kin_weight) -> dict[str, torch.Tensor]:
    """L_FM + λ L_KIN on clean normalised anchors x1 (B, N, 7) with one fresh draw per sample (x0 (B, N, 7), then
    t (B,), from ``generator``), all N anchors. Returns ``loss_fm``, ``loss_kin`` (λ·kin; a zero tensor without
    any Jacobian when ``use_kin`` is False) and the detached ``fm``, ``kin``, ``anchor_error`` (N,) =
    E_b ||e_i||², ``t_mean``."""
    check_anchors(x1, "anchors")
    x0 = gaussian_noise(x1.shape, generator, x1.device, x1.dtype)
    t = sample_flow_time(x1.shape[0], generator, time_distribution, device=x1.device, dtype=x1.dtype)
    errors = velocity_errors(model, feature, x1, x0, t, eps)
    fm = errors.square().sum(-1)
    loss_fm = fm.mean()
    if use_kin:
        kin = kinematic_errors(errors, x1).mean()
        loss_kin = kin_weight * kin
    else:
        kin = loss_kin = torch.zeros((), dtype=x1.dtype, device=x1.device)
    return {"loss_fm": loss_fm, "loss_kin": loss_kin, "fm": loss_fm.detach(), "kin": kin.detach(),
            "anchor_error": fm.detach().mean(0), "t_mean": t.mean().detach()}

