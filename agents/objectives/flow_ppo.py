"""PPO-clip over the noisy K-step flow chain with group-relative advantages (GRPO-style), as a TorchRL ``LossModule``.

The policy is the Gaussian chain of agents.objectives.flow_chain (x_{k+1} = μ_θ(x_k, t_k) + σ_k ε on the interior
anchors, endpoints pinned). At collection the chain (B, K+1, N, 7) (pre-clip states) and its log-density log π_old
(B,) are stored; the loss recomputes log π_θ of the same chain (one batched network call) and, with D the number of
Gaussian dimensions (steps with σ_k > 0 × interior anchors × 7):

    log ρ    = (log π_θ − log π_old) / D        ("mean": per-dimension ratio, a geometric mean, the DDPO / Flow-GRPO /
                                                 ReinFlow convention) or without / D ("sum": the exact chain ratio)
    A_b      = clip((r_b − mean_g r) / (std_g r + δ), ±A_max)                      group-relative advantage
    L_clip   = −mean_b min(ρ_b A_b, clip(ρ_b, 1 − ε, 1 + ε) A_b)
    L_KL     = c_KL · mean_b KL_b,  KL_b = Σ_{k: σ_k>0} Σ_{interior} (μ_θ,k − μ_ref,k)² / (2σ_k²)  (/ D for "mean")

One ratio per chain (whole-chain credit, not per denoising step: with K = 2 it is the simpler estimator; reference
rl-finetuning §4.11). KL is the analytic Gaussian KL per step at the stored states, as in Flow-GRPO, against a frozen
deep copy of the policy taken at construction (only when ``kl_coef`` > 0). Advantages use the whole group present in
the batch: a minibatch must hold complete groups (reward and group id are stored per sample).

Dropout must be off in the policy during collection and updates (``model.eval()``, or dropout 0): the ratio compares
two evaluations of the same stochastic policy, and a dropout mask makes ρ ≠ 1 before any update. ``sample`` and
``forward`` raise ValueError when a dropout module of the policy is active.

Defaults where the references differ: σ = 0.05 per step (reference §4.2: 0.05–0.2 in normalised units keeps the
last step's noise small in the action); ε = 0.01 with the "mean" convention (ReinFlow, DPPO); A_max = 5 (DDPO,
Flow-GRPO); δ = 0.01 (metres for the clearance reward, see agents.objectives.rwr); c_KL = 0.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from agents.objectives.common import check_rewards, encode_clouds, frozen_copy, group_advantages, read_inputs
from agents.objectives.flow_chain import (check_chain, check_sigma, gaussian_kl, gaussian_log_prob,
                                          num_stochastic_dims, sample_noisy_chain, step_means)
from raft_gym.validate import check_choice, check_number, check_positive

LOG_PROB_REDUCTIONS = ("mean", "sum")


def check_no_dropout(model: torch.nn.Module) -> None:
    """ValueError if a dropout module of ``model`` is active (training mode, p > 0): ρ needs a fixed policy."""
    for name, module in model.named_modules():
        if module.training and isinstance(module, torch.nn.modules.dropout._DropoutNd) and module.p > 0:
            raise ValueError(f"dropout is active in the policy ({name or 'model'}, p = {module.p}): the chain's "
                             "log-probability needs a fixed policy; call model.eval() or build it with dropout 0")


class FlowPPOLoss(LossModule):
    """PPO-clip on the noisy flow chain with group-relative advantages (module docstring for the maths).

    ``forward(td)`` reads (keys remappable with ``set_keys``): ``points`` (B, P, 4) the observation cloud the chain
    was sampled for, ``chain`` (B, K+1, N, 7) normalised pre-clip states, ``log_prob`` (B,) log π_old in nats (the
    summed density, as ``sample`` returns it), ``reward`` (B,), ``group`` (B,) integer problem id. None of them
    may require grad. Returns (batch_size []): ``loss_objective``, ``loss_kl`` (zero when ``kl_coef`` = 0) and the
    detached diagnostics ``clip_fraction``, ``kl_approx`` (mean (ρ − 1) − log ρ), ``mean_ratio``, ``max_ratio``,
    ``min_ratio``, ``kl`` (reduced like the log-ratio), ``advantage_std``, ``log_prob`` (mean log π_θ, nats).

    ``sample(points, q_start, q_goal, generator)`` collects with this loss's policy, σ and K.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys: ``points``, ``chain``, ``log_prob`` (stored at collection), ``reward``, ``group``."""

        points: NestedKey = "points"
        chain: NestedKey = "chain"
        log_prob: NestedKey = "log_prob"
        reward: NestedKey = "reward"
        group: NestedKey = "group"

    default_keys = _AcceptedKeys
    out_keys = ["loss_objective", "loss_kl", "clip_fraction", "kl_approx", "mean_ratio", "max_ratio", "min_ratio",
                "kl", "advantage_std", "log_prob"]

    def __init__(self, model: torch.nn.Module, sigma: float | Sequence[float] = 0.05, num_steps: int = 2,
                 clip_epsilon: float = 0.01, kl_coef: float = 0.0, log_prob_reduction: str = "mean",
                 advantage_clip: float = 5.0, std_eps: float = 1e-2, eps: float = 0.05):
        super().__init__()
        self.sigma = check_sigma(sigma, num_steps)
        if not any(s > 0 for s in self.sigma):
            raise ValueError(f"at least one step needs sigma > 0 for a policy gradient, got {sigma!r}")
        self.num_steps = num_steps
        self.clip_epsilon = check_positive("clip_epsilon", clip_epsilon)
        self.register_coeff_buffer("kl_coef", check_number("kl_coef", kl_coef, 0))
        self.log_prob_reduction = check_choice("log_prob_reduction", log_prob_reduction, LOG_PROB_REDUCTIONS)
        self.advantage_clip = check_positive("advantage_clip", advantage_clip)
        self.std_eps = check_positive("std_eps", std_eps)
        self.eps = check_positive("eps", eps)
        self.policy = model
        self.reference = frozen_copy(model) if kl_coef > 0 else None

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.points, k.chain, k.log_prob, k.reward, k.group]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def train(self, mode: bool = True):
        super().train(mode)
        if self.reference is not None:
            self.reference.eval()
        return self

    @torch.no_grad()
    def sample(self, points: torch.Tensor, q_start: torch.Tensor, q_goal: torch.Tensor,
               generator: torch.Generator | None = None) -> TensorDict:
        """Collect: TensorDict (batch [B]) with ``anchors`` (B, N, 7) radians (clipped to the joint limits),
        ``chain`` (B, K+1, N, 7) and ``log_prob`` (B,), under the default key names (flow_chain.sample_noisy_chain)."""
        check_no_dropout(self.policy)
        feature = encode_clouds(self.policy, points)
        anchors, chain, log_prob = sample_noisy_chain(self.policy, feature, q_start, q_goal, self.sigma,
                                                      self.num_steps, generator, eps=self.eps)
        return TensorDict({"anchors": anchors, "chain": chain, "log_prob": log_prob}, batch_size=[q_start.shape[0]])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        points, chain, old_log_prob, reward, group = read_inputs(tensordict, self.in_keys)
        check_chain(chain)
        batch = chain.shape[0]
        if chain.shape[1] - 1 != self.num_steps:
            raise ValueError(f"chain has {chain.shape[1] - 1} steps, the loss was built for {self.num_steps}")
        if (not isinstance(old_log_prob, torch.Tensor) or old_log_prob.shape != (batch,)
                or not torch.isfinite(old_log_prob).all()):
            raise ValueError(f"log_prob must be a finite tensor of shape ({batch},)")
        check_rewards(reward, group, batch)
        if any(v.requires_grad for v in (chain, old_log_prob, reward)):
            raise ValueError("chain, log_prob and reward are collection data and must not require grad")
        check_no_dropout(self.policy)
        dims = num_stochastic_dims(chain.shape[2], self.sigma)
        scale = dims if self.log_prob_reduction == "mean" else 1

        means = step_means(self.policy, encode_clouds(self.policy, points), chain, self.eps)
        log_prob = gaussian_log_prob(chain, means, self.sigma)
        log_ratio = (log_prob - old_log_prob.to(log_prob.dtype)) / scale
        ratio = log_ratio.exp()
        advantage = group_advantages(reward.to(log_prob.dtype), group, self.std_eps)
        advantage = advantage.clamp(-self.advantage_clip, self.advantage_clip)
        clipped = ratio.clamp(1 - self.clip_epsilon, 1 + self.clip_epsilon)
        loss_objective = -torch.minimum(ratio * advantage, clipped * advantage).mean()
        if self.reference is not None:
            with torch.no_grad():
                ref_means = step_means(self.reference, encode_clouds(self.reference, points), chain, self.eps)
            kl = gaussian_kl(means, ref_means, self.sigma) / scale
        else:
            kl = torch.zeros_like(log_prob)
        ratio_d = ratio.detach()
        return TensorDict({
            "loss_objective": loss_objective,
            "loss_kl": self.kl_coef * kl.mean(),
            "clip_fraction": ((ratio_d - 1).abs() > self.clip_epsilon).to(ratio_d.dtype).mean(),
            "kl_approx": ((ratio_d - 1) - log_ratio.detach()).mean(),
            "mean_ratio": ratio_d.mean(),
            "max_ratio": ratio_d.max(),
            "min_ratio": ratio_d.min(),
            "kl": kl.detach().mean(),
            "advantage_std": advantage.std(unbiased=False),
            "log_prob": log_prob.detach().mean(),
        }, batch_size=[])
