"""Reward-weighted flow matching (RWR / AWR with a group baseline) as a TorchRL ``LossModule``.

For samples A_b of the policy itself, grouped by problem (G samples of the same context c share a group id):

    z_b   = (r_b − mean_g r) / (std_g r + δ)                    group-normalised reward (AWR advantage, group
                                                                 baseline; population std, δ = ``std_eps``)
    w̃_b   = min(exp(β z_b), w_max)                              clipped exponential weight
    w_b   = w̃_b / mean_g w̃                                      self-normalised: weights average 1 in every group
    L_RWR = (1/B) Σ_b w_b ℓ_θ(A_b; c_b)                         weights detached

ℓ_θ is the flow-matching likelihood surrogate of agents.objectives.common (the per-sample error on the interior
anchors, averaged over ``num_mc`` draws of (t, x_0); the pinned endpoints are the sample's conditioning q_s / q_g,
not drawn by the flow, so they carry no reward signal): the surrogate NLL (reference rl-finetuning §1.6). No
log-probability is needed, so the samples may come from any sampler (e.g. the deterministic Euler sampler of
agents.flow).

Choices where the references are silent: the per-group normalisation of the weights (w̃ alone, as in DPPO, makes
the loss scale follow exp(β z)); δ = 0.01 (metres for the clearance reward: the paper's preference margin, so that
groups whose spread is far below 1 cm get small advantages); β = 1 and w_max = 100 (DPPO's cap).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from agents.flow import TIME_DISTRIBUTIONS, check_anchors
from agents.objectives.common import (check_rewards, encode_clouds, group_advantages, group_mean, read_inputs,
                                      shared_draws, surrogate_nll)
from raft_gym.robot import normalize_joints
from raft_gym.validate import check_choice, check_int, check_number, check_positive


def rwr_weights(reward: torch.Tensor, group: torch.Tensor, beta: float | torch.Tensor, weight_clip: float = 100.0,
                std_eps: float = 1e-2, normalize: bool = True) -> torch.Tensor:
    """w_b (B,): min(exp(β z_b), w_max), divided by its group mean when ``normalize`` (module docstring)."""
    return _weights(group_advantages(reward, group, std_eps), group, beta, weight_clip, normalize)


def _weights(z: torch.Tensor, group: torch.Tensor, beta, weight_clip: float, normalize: bool) -> torch.Tensor:
    w = torch.exp(beta * z).clamp(max=weight_clip)  # exp may overflow to inf: clamped to w_max
    return w / group_mean(w, group) if normalize else w


class RWRLoss(LossModule):
    """Reward-weighted flow matching on the policy's own samples (module docstring for the maths).

    ``forward(td)`` reads (keys remappable with ``set_keys``):
    ``points`` (B, P, 4) observation cloud, ``anchors`` (B, N, 7) the policy's samples in radians (N ≥ 3),
    ``reward`` (B,) float, ``group`` (B,) integer problem id (samples of one problem share it; a minibatch must
    hold whole groups, since the baseline and the normalisation use the members present).
    Returns (batch_size []): ``loss_rwr`` and the detached diagnostics ``sample_fm`` (unweighted mean ℓ_θ of the
    samples), ``weight_max``, ``weight_ess`` ((Σw)² / (B Σw²) ∈ (0, 1]), ``weight_clip_fraction`` (share of weights
    at w_max),
    ``reward_mean``. (t, x_0) come from the loss's own ``torch.Generator`` (``seed`` / ``generator``).
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys: ``points`` (B, P, 4), ``anchors`` (B, N, 7) radians, ``reward`` (B,), ``group`` (B,)."""

        points: NestedKey = "points"
        anchors: NestedKey = "anchors"
        reward: NestedKey = "reward"
        group: NestedKey = "group"

    default_keys = _AcceptedKeys
    out_keys = ["loss_rwr", "sample_fm", "weight_max", "weight_ess", "weight_clip_fraction", "reward_mean"]

    def __init__(self, model: torch.nn.Module, beta: float = 1.0, weight_clip: float = 100.0, std_eps: float = 1e-2,
                 normalize_weights: bool = True, num_mc: int = 1, eps: float = 0.05,
                 time_distribution: str = "uniform", *, seed: int = 0, generator: torch.Generator | None = None):
        super().__init__()
        self.register_coeff_buffer("beta", check_number("beta", beta, 0))
        self.weight_clip = check_positive("weight_clip", weight_clip)
        if self.weight_clip < 1:
            raise ValueError(f"weight_clip must be >= 1 (exp(0) = 1 weighs an average sample), got {weight_clip}")
        self.std_eps = check_positive("std_eps", std_eps)
        self.normalize_weights = bool(normalize_weights)
        self.num_mc = check_int("num_mc", num_mc, 1)
        self.eps = check_positive("eps", eps)
        self.time_distribution = check_choice("time_distribution", time_distribution, TIME_DISTRIBUTIONS)
        self.policy = model
        self.generator = generator if generator is not None else torch.Generator().manual_seed(seed)

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.points, k.anchors, k.reward, k.group]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        points, anchors, reward, group = read_inputs(tensordict, self.in_keys)
        check_anchors(anchors, "anchors")
        if anchors.shape[1] < 3:
            raise ValueError(f"anchors must have shape (B, N >= 3, 7), got {tuple(anchors.shape)}")
        batch, n = anchors.shape[:2]
        check_rewards(reward, group, batch)
        z = group_advantages(reward.detach().to(anchors.dtype), group, self.std_eps)
        w = _weights(z, group, self.beta, self.weight_clip, self.normalize_weights)
        x1 = normalize_joints(anchors)
        x0, t = shared_draws(self.generator, self.num_mc, batch, n, self.time_distribution, x1.device, x1.dtype)
        losses = surrogate_nll(self.policy, encode_clouds(self.policy, points), x1, x0, t, self.eps)
        return TensorDict({
            "loss_rwr": (w * losses).mean(),
            "sample_fm": losses.detach().mean(),
            "weight_max": w.max(),
            "weight_ess": w.sum().square() / (batch * w.square().sum()),
            "weight_clip_fraction": (torch.exp(self.beta * z) >= self.weight_clip).to(x1.dtype).mean(),
            "reward_mean": reward.detach().mean().to(x1.dtype),
        }, batch_size=[])
