"""Best-of-group supervised fine-tuning: a fine-tuning method of one's own, registered with raft-gym from this file
(docs/custom_method.md walks through it).

Filtered behaviour cloning on the policy's own samples, as in RAFT (Dong et al. 2023, "Reward rAnked FineTuning"):
every iteration draws G plans per training problem p (the online methods' rollout), keeps the best one of each
group, b*(p) = argmax_{b ∈ p} r_b, if its reward clears r_min, and fits the policy to it with the flow-matching
likelihood surrogate ℓ_θ (agents.objectives.common.surrogate_nll):

    k_p    = 1[r_{b*(p)} ≥ r_min]
    L_BoG  = Σ_p k_p ℓ_θ(A_{b*(p)}; c_p) / max(1, Σ_p k_p)

It is RWR's β → ∞ limit (the group-normalised weights exp(β z_b) / mean_g exp(β z) tend to G on the argmax and 0
elsewhere) without RWR's weight clip: no temperature to tune, one threshold. r_min = 0 keeps a plan only when it
is collision-free (clearance d_min ≥ 0) and, with ``env.reward: rule``, within the joint limits and free of self
collision (those plans score d_min − 10 m).

    raft-gym finetune --config examples/custom_method/best_of_group.yaml
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from agents.data import derive_seed
from agents.objectives.common import check_rewards, group_mean, read_inputs, shared_draws, surrogate_nll
from agents.train.config import check_float, check_int
from agents.train.methods import OnlineFineTuning, register_method
from raft_gym.robot import normalize_joints


def group_best(reward: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """(P,) the row of the highest reward of each of the P groups (the first on ties), groups in id order."""
    _, inverse = torch.unique(group, return_inverse=True)
    groups, rows = int(inverse.max()) + 1, torch.arange(len(reward), device=reward.device)
    best = reward.new_full((groups,), -math.inf).scatter_reduce(0, inverse, reward, "amax")
    top = reward == best[inverse]
    return rows.new_full((groups,), len(reward)).scatter_reduce(0, inverse[top], rows[top], "amin")


class BestOfGroupLoss(LossModule):
    """L_BoG (module docstring). ``forward(td)`` reads ``points`` (B, P, 4), ``anchors`` (B, N, 7) radians,
    ``reward`` (B,), ``group`` (B,) (a batch of whole groups) and returns ``loss_best_of_group`` plus the detached
    ``kept_fraction`` (share of groups whose best clears r_min), ``best_reward`` (mean r_{b*}) and ``reward_gap``
    (mean r_{b*} − group mean)."""

    @dataclass
    class _AcceptedKeys:
        points: NestedKey = "points"
        anchors: NestedKey = "anchors"
        reward: NestedKey = "reward"
        group: NestedKey = "group"

    default_keys = _AcceptedKeys
    out_keys = ["loss_best_of_group", "kept_fraction", "best_reward", "reward_gap"]

    def __init__(self, model: torch.nn.Module, min_reward: float = -math.inf, num_mc: int = 1, eps: float = 0.05,
                 time_distribution: str = "uniform", *, seed: int = 0):
        super().__init__()
        self.policy, self.min_reward, self.num_mc = model, min_reward, num_mc
        self.eps, self.time_distribution = eps, time_distribution
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def in_keys(self):
        return list(dataclasses.astuple(self.tensor_keys))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        points, anchors, reward, group = read_inputs(tensordict, self.in_keys)
        check_rewards(reward, group, anchors.shape[0])
        best = group_best(reward, group)
        kept = (reward[best] >= self.min_reward).to(anchors.dtype)
        x1 = normalize_joints(anchors[best])
        x0, t = shared_draws(self.generator, self.num_mc, len(best), x1.shape[1], self.time_distribution,
                             x1.device, x1.dtype)
        nll = surrogate_nll(self.policy, self.policy.encode(points[best]), x1, x0, t, self.eps)
        return TensorDict({"loss_best_of_group": (kept * nll).sum() / kept.sum().clamp(min=1),
                           "kept_fraction": kept.mean(),
                           "best_reward": reward[best].mean(),
                           "reward_gap": (reward - group_mean(reward, group))[best].mean()}, batch_size=[])


@dataclass
class BestOfGroupSettings:
    """The ``best_of_group`` config section: ``min_reward`` r_min (reward units; null: keep every group's best) and
    ``num_mc`` draws of (t, x_0) per kept plan."""

    min_reward: float | None = 0.0
    num_mc: int = 1

    def __post_init__(self):
        self.min_reward = check_float("best_of_group.min_reward", self.min_reward, none=True)
        check_int("best_of_group.num_mc", self.num_mc, 1)


@register_method
class BestOfGroup(OnlineFineTuning):
    """The rollout of the online methods (deterministic sampler, G plans per problem), then L_BoG (+ L_FM on the
    expert demos with ``expert_fm``) on minibatches of whole groups."""

    name = "best_of_group"
    Settings = BestOfGroupSettings
    LOSS_TERMS = ("best_of_group", "fm", "kin")

    def build_loss(self) -> BestOfGroupLoss:
        s = self.settings
        return BestOfGroupLoss(self.policy, -math.inf if s.min_reward is None else s.min_reward, s.num_mc,
                               seed=self.cfg.seed, **self.fm_kwargs())

    def seed_objective(self, step: int) -> None:
        self.loss.generator.manual_seed(derive_seed(self.cfg.seed, step, 0, 2))
