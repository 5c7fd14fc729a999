"""Reward-weighted flow matching (RWR / AWR with a group baseline) as a TorchRL ``LossModule``.

For samples A_b of the policy itself, grouped by problem (G samples of the same context c share a group id):

    z_b   = (r_b − mean_g r) / (std_g r + δ)                    group-normalised reward (AWR advantage, group
                                                                 baseline; population std, δ = ``std_eps``)
    w̃_b   = min(exp(β z_b), w_max)                              clipped exponential weight
    w_b   = w̃_b / mean_g w̃                                      self-normalised: weights average 1 in every group
    L_RWR = (1/B) Σ_b w_b ℓ_θ(A_b; c_b)                         weights detached

ℓ_θ is the per-sample flow-matching loss of agents.objectives.flow_matching on the interior anchors (the pinned
endpoints are the sample's conditioning q_s / q_g, not drawn by the flow, so they carry no reward signal), averaged
over ``num_mc`` draws of (t, x_0) — the surrogate NLL (reference rl-finetuning §1.6). No log-probability is needed,
so the samples may come from any sampler (e.g. the deterministic Euler sampler of agents.flow).

Choices where the references are silent: the per-group normalisation of the weights (w̃ alone, as in DPPO, makes
the loss scale follow exp(β z)); δ = 0.01 (metres for the clearance reward: the paper's preference margin, so that
groups whose spread is far below 1 cm get small advantages); β = 1 and w_max = 100 (DPPO's cap).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from agents.flow import check_anchors, gaussian_noise, sample_flow_time
from agents.objectives.flow_matching import FlowMatchingLoss
from raft_gym.robot import normalize_joints


def check_float(name: str, value, low: float = 0, low_open: bool = False) -> float:
    """``value`` as a float; ValueError unless it is a finite number (not a bool) ≥ ``low`` (> when ``low_open``)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < low or (low_open and value == low):
        raise ValueError(f"{name} must be a finite float {'>' if low_open else '>='} {low}, got {value!r}")
    return float(value)


def check_positive_int(name: str, value) -> int:
    """``value`` itself; ValueError unless it is an int ≥ 1 (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def read_inputs(tensordict: TensorDictBase, keys: list) -> list:
    """The entries ``keys`` of ``tensordict``, in order; KeyError naming the first one missing."""
    values = [tensordict.get(k, None) for k in keys]
    for key, value in zip(keys, values):
        if value is None:
            raise KeyError(f"input tensordict has no {key!r} entry (see set_keys)")
    return values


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


def group_mean(values: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """(B,) mean of ``values`` (B,) over the members of each sample's group."""
    _, inverse, counts = torch.unique(group, return_inverse=True, return_counts=True)
    sums = values.new_zeros(counts.numel()).index_add_(0, inverse, values)
    return (sums / counts.to(values.dtype))[inverse]


def group_advantages(reward: torch.Tensor, group: torch.Tensor, std_eps: float = 1e-2) -> torch.Tensor:
    """A_b = (r_b − mean_g r) / (std_g r + δ) (B,), population std within each group; singleton groups get 0."""
    check_rewards(reward, group)
    check_float("std_eps", std_eps, low_open=True)
    centred = reward - group_mean(reward, group)
    return centred / (group_mean(centred.square(), group).sqrt() + std_eps)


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
    Returns (batch_size []): ``loss_rwr`` and the detached diagnostics ``fm`` (unweighted mean ℓ_θ),
    ``weight_max``, ``weight_ess`` ((Σw)² / (B Σw²) ∈ (0, 1]), ``clip_fraction`` (share of weights at w_max),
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
    out_keys = ["loss_rwr", "fm", "weight_max", "weight_ess", "clip_fraction", "reward_mean"]

    def __init__(self, model: torch.nn.Module, beta: float = 1.0, weight_clip: float = 100.0, std_eps: float = 1e-2,
                 normalize_weights: bool = True, num_mc: int = 1, eps: float = 0.05,
                 time_distribution: str = "uniform", *, seed: int = 0, generator: torch.Generator | None = None):
        super().__init__()
        self.register_coeff_buffer("beta", check_float("beta", beta))
        self.weight_clip = check_float("weight_clip", weight_clip, low_open=True)
        if self.weight_clip < 1:
            raise ValueError(f"weight_clip must be >= 1 (exp(0) = 1 weighs an average sample), got {weight_clip}")
        self.std_eps = check_float("std_eps", std_eps, low_open=True)
        self.normalize_weights = bool(normalize_weights)
        self.num_mc = check_positive_int("num_mc", num_mc)
        gen = generator if generator is not None else torch.Generator().manual_seed(seed)
        self.fm = FlowMatchingLoss(model, use_kin=False, eps=eps, time_distribution=time_distribution, generator=gen)

    @property
    def policy(self) -> torch.nn.Module:
        return self.fm.model

    @property
    def generator(self) -> torch.Generator:
        return self.fm.generator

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
        m = self.num_mc
        x0 = gaussian_noise((m * batch, n, 7), self.generator, x1.device, x1.dtype)
        t = sample_flow_time(m * batch, self.generator, self.fm.time_distribution, device=x1.device, dtype=x1.dtype)
        interior = torch.ones(n, dtype=torch.bool, device=x1.device)
        interior[[0, -1]] = False
        feature = self.policy.encode(points)
        losses = self.fm.per_sample_losses(x1=x1.repeat(m, 1, 1), x0=x0, t=t, feature=feature.repeat(m, 1),
                                           anchor_mask=interior).reshape(m, batch).mean(0)
        return TensorDict({
            "loss_rwr": (w * losses).mean(),
            "fm": losses.detach().mean(),
            "weight_max": w.max(),
            "weight_ess": w.sum().square() / (batch * w.square().sum()),
            "clip_fraction": (torch.exp(self.beta * z) >= self.weight_clip).to(x1.dtype).mean(),
            "reward_mean": reward.detach().mean().to(x1.dtype),
        }, batch_size=[])
