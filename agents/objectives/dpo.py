"""Clearance-aware preference tuning: Flow-DPO with an expert flow-matching anchor (paper eqs. reward, dpo, total).

For a context c with winner A^w and loser A^l (radians), and M Monte Carlo draws (t_m, x_0^m):

    ℓ_f(A; t, x_0)  = per-sample L_FM of model f on the interior anchors     (objectives.common.surrogate_nll)
    r_f(A)          = −(1/M) Σ_m ℓ_f(A; t_m, x_0^m)                           implicit reward, f ∈ {θ, ref}
    m               = (r_θ^w − r_θ^l) − (r_ref^w − r_ref^l)                   reward margin
    L_DPO           = −E log σ(β m)
    L               = L_DPO + L_FM(θ; expert A^1)   (+ λ L_KIN when ``use_kin``)

Each draw (t_m, x_0^m) is shared by the four evaluations {θ, ref} × {w, l} of its pair (paper, Implementation
Details: M = 4, β = 100); draws are independent across pairs and across m. The pinned endpoints are excluded from ℓ
(they are the conditioning q_s / q_g). The reference is a frozen deep copy of the policy taken at construction
(``requires_grad`` False, kept in eval mode by ``train()``); it is an ``nn.Module`` inside the loss rather than
torchrl's functional ``target_*_params``, because the policy and the reference must be able to sit in different
train / eval modes. Build the optimiser from ``loss.policy.parameters()``; to re-sync the reference (Flow-GRPO's
``ref_update_step``) copy ``loss.policy.state_dict()`` into ``loss.reference``.

Choices where the paper is silent: β multiplies the margin directly as in eq. (dpo) (Diffusion-DPO's code folds a
factor ½ into β); ℓ is the mean over interior anchors of the squared velocity error summed over the 7 joints, so β
is tied to that reduction; the expert term is plain L_FM (eq. total; L_KIN optional); its (t, x_0) are drawn
first from the same generator, then the M × B pair draws. Dropout: with dropout active in the policy the four
evaluations see different masks and the loss at initialisation is not log 2 — put the policy in eval mode (or
build it with dropout 0) to keep the shared-noise cancellation exact (TRL's DPO trainer disables dropout by default).

Diagnostics, detached: ``implicit_accuracy`` = share of pairs with m > 0 (0 at initialisation, where m = 0
exactly), ``reward_margin`` = mean m, ``winner_fm`` / ``loser_fm`` (policy) and ``*_ref``, their differences
``winner_fm_delta`` = ℓ_θ^w − ℓ_ref^w and ``loser_fm_delta``, and ``likelihood_drift`` = share of pairs whose winner
AND loser surrogate NLL rose above the reference (both likelihoods fell): the "likelihood underdetermination" failure
mode of plain Flow-DPO (reference rl-finetuning §1.1, §4.10). A sustained rise of ``likelihood_drift`` and of
``winner_fm_delta`` > 0 means DPO is pushing the loser away faster than it pulls the winner up.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from agents.flow import TIME_DISTRIBUTIONS, check_anchors
from agents.objectives.common import (check_points, encode_clouds, flow_matching_terms, frozen_copy, read_inputs,
                                      shared_draws, surrogate_nll)
from raft_gym.robot import normalize_joints
from raft_gym.validate import check_choice, check_int, check_number


def _check_pair_anchors(x: torch.Tensor, name: str) -> None:
    check_anchors(x, name)
    if x.shape[1] < 3:
        raise ValueError(f"{name} must have shape (B, N >= 3, 7), got {tuple(x.shape)}")


class DPOLoss(LossModule):
    """Flow-DPO on preference pairs plus flow matching on expert anchors (module docstring for the maths).

    ``forward(td)`` reads (keys remappable with ``set_keys``), all anchors in radians with A[:, 0] = q_s:
    ``points`` (B, P, 4) the observation cloud of each pair's context, ``winner`` and ``loser`` (B, N, 7) the
    preferred / rejected anchor sequences (N ≥ 3), ``anchors`` (B, N', 7) the expert demonstration of the same
    context (the key a DemoDataset batch already carries). Returns (batch_size []): ``loss_dpo``, ``loss_fm``,
    ``loss_kin`` (zero unless ``use_kin``) — a trainer sums the ``loss_*`` — and the detached diagnostics
    ``dpo``, ``fm``, ``implicit_accuracy``, ``reward_margin``, ``winner_fm``, ``loser_fm``, ``winner_fm_ref``,
    ``loser_fm_ref``, ``winner_fm_delta``, ``loser_fm_delta``, ``likelihood_drift``.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys: ``points`` (B, P, 4); ``winner``, ``loser``, ``anchors`` (expert) (B, N, 7) radians."""

        points: NestedKey = "points"
        winner: NestedKey = "winner"
        loser: NestedKey = "loser"
        anchors: NestedKey = "anchors"

    default_keys = _AcceptedKeys
    out_keys = ["loss_dpo", "loss_fm", "loss_kin", "dpo", "fm", "implicit_accuracy", "reward_margin", "winner_fm",
                "loser_fm", "winner_fm_ref", "loser_fm_ref", "winner_fm_delta", "loser_fm_delta", "likelihood_drift"]

    def __init__(self, model: torch.nn.Module, beta: float = 100.0, num_mc: int = 4, eps: float = 0.05,
                 time_distribution: str = "uniform", use_kin: bool = False, kin_weight: float = 1.0, *,
                 seed: int = 0, generator: torch.Generator | None = None):
        super().__init__()
        self.register_coeff_buffer("beta", check_number("beta", beta, 0))
        self.register_coeff_buffer("kin_weight", check_number("kin_weight", kin_weight, 0))
        self.num_mc = check_int("num_mc", num_mc, 1)
        if not (isinstance(eps, (int, float)) and 0 < eps < 1):
            raise ValueError(f"eps must be in (0, 1), got {eps!r}")
        self.eps = float(eps)
        self.time_distribution = check_choice("time_distribution", time_distribution, TIME_DISTRIBUTIONS)
        self.use_kin = bool(use_kin)
        self.policy = model
        self.reference = frozen_copy(model)
        #: the one generator of every draw (expert term first, then the pair draws); its state resumes a run exactly
        self.generator = generator if generator is not None else torch.Generator().manual_seed(seed)

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.points, k.winner, k.loser, k.anchors]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def train(self, mode: bool = True):
        super().train(mode)
        self.reference.eval()
        return self

    def _pair_losses(self, model: torch.nn.Module, feature: torch.Tensor, x1: torch.Tensor, x0: torch.Tensor,
                     t: torch.Tensor) -> torch.Tensor:
        """(2, B) ℓ of winner (row 0) and loser (row 1) averaged over the M draws; ``feature`` (B, F) the pairs'
        scene features, x1 (2, B, N, 7), x0 (M, B, N, 7) and t (M, B) shared by the winner and the loser of a pair."""
        m, batch, n = x0.shape[:3]
        losses = surrogate_nll(model, feature, x1.reshape(2 * batch, n, 7),
                               x0[:, None].expand(m, 2, batch, n, 7).reshape(m, -1, n, 7),
                               t[:, None].expand(m, 2, batch).reshape(m, -1), self.eps)
        return losses.reshape(2, batch)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        points, winner, loser, expert = read_inputs(tensordict, self.in_keys)
        _check_pair_anchors(winner, "winner")
        _check_pair_anchors(loser, "loser")
        if loser.shape != winner.shape:
            raise ValueError(f"winner {tuple(winner.shape)} and loser {tuple(loser.shape)} must have the same shape")
        batch, n = winner.shape[:2]
        if not isinstance(expert, torch.Tensor) or expert.ndim != 3 or expert.shape[0] != batch:
            raise ValueError(f"expert anchors must be (B={batch}, N, 7), got {getattr(expert, 'shape', expert)}")
        check_anchors(expert, "anchors")
        check_points(points, batch)
        feature = encode_clouds(self.policy, points)   # one encoding for the expert term and the pairs
        expert_out = flow_matching_terms(self.policy, feature, normalize_joints(expert),
                                         self.generator, eps=self.eps, time_distribution=self.time_distribution,
                                         use_kin=self.use_kin, kin_weight=self.kin_weight)

        x1 = normalize_joints(torch.stack([winner, loser]))
        x0, t = shared_draws(self.generator, self.num_mc, batch, n, self.time_distribution, x1.device, x1.dtype)
        policy_loss = self._pair_losses(self.policy, feature, x1, x0, t)
        with torch.no_grad():
            ref_loss = self._pair_losses(self.reference, encode_clouds(self.reference, points), x1, x0, t)
        # r = −ℓ, so m = (r_θ^w − r_θ^l) − (r_ref^w − r_ref^l) = (ℓ_θ^l − ℓ_θ^w) − (ℓ_ref^l − ℓ_ref^w)
        margin = (policy_loss[1] - policy_loss[0]) - (ref_loss[1] - ref_loss[0])
        loss_dpo = -F.logsigmoid(self.beta * margin).mean()
        delta = (policy_loss - ref_loss).detach()
        dtype = x1.dtype
        return TensorDict({
            "loss_dpo": loss_dpo,
            "loss_fm": expert_out["loss_fm"],
            "loss_kin": expert_out["loss_kin"],
            "dpo": loss_dpo.detach(),
            "fm": expert_out["fm"],
            "implicit_accuracy": (margin > 0).to(dtype).mean(),
            "reward_margin": margin.detach().mean(),
            "winner_fm": policy_loss[0].detach().mean(),
            "loser_fm": policy_loss[1].detach().mean(),
            "winner_fm_ref": ref_loss[0].mean(),
            "loser_fm_ref": ref_loss[1].mean(),
            "winner_fm_delta": delta[0].mean(),
            "loser_fm_delta": delta[1].mean(),
            "likelihood_drift": ((delta[0] > 0) & (delta[1] > 0)).to(dtype).mean(),
        }, batch_size=[])
