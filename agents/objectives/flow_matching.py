"""Anchor flow-matching loss L = L_FM + λ L_KIN as a TorchRL ``LossModule`` (paper eqs. fm, jac).

With the per-anchor velocity error e_i = û_i − u_i (normalised joint units per unit flow time, see agents.flow):

    L_FM  = E_b [ (1/N) Σ_i ||e_i||² ]                     norm over the 7 joints, all N anchors
    L_KIN = E_b [ (1/N) Σ_i ||J(a_i) D e_i||² ]             J (6×7) geometric Jacobian of right_gripper at the
                                                            ground-truth anchor a_i (radians), D = diag of the joint
                                                            half-ranges (hi − lo)/2, so D e_i is in rad per unit
                                                            flow time and J D e_i is an end-effector twist (m, rad)

The target velocity is u = A^(1) − A^(0) on the interior and 0 at the two clean endpoints (t = 1), where the clipped
velocity makes e = (Â^(1) − q)/ε: the endpoint outputs are supervised towards the given q_s / q_g. The paper's
L_FM is an expectation of ||û − u||² without a stated normalisation; the 1/N anchor mean (and sum over joints) is
chosen to match L_KIN's form. λ = ``kin_weight`` (paper: 1).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from agents.flow import TIME_DISTRIBUTIONS, check_anchors
from agents.objectives.common import (anchor_mean, check_points, flow_matching_terms, kinematic_errors, read_inputs,
                                      velocity_errors)
from raft_gym.robot import normalize_joints
from raft_gym.validate import check_choice, check_number


class FlowMatchingLoss(LossModule):
    """Flow matching with x1-prediction and the kinematics-aware term.

    ``model`` has ``encode(points (B, P, 4)) -> (B, F)`` and ``forward(x_t (B, N, 7), t (B, N), feature) -> x1_hat``.
    ``forward(td)`` reads ``points`` (B, P, 4) and ``anchors`` (B, N, 7) (radians, ground truth, A[:, 0] = q_s,
    A[:, −1] = q_g; keys remappable with ``set_keys``), draws x0 ~ N(0, I) (B, N, 7) then t (B,) from the loss's own
    ``torch.Generator`` (``seed`` / ``generator`` / ``set_generator``; CPU by default, its state is what a training
    loop checkpoints for an exact resume) and returns, with batch_size []:
    ``loss_fm``, ``loss_kin`` (= λ·kin; a zero tensor when ``use_kin`` is False, no Jacobian evaluated), and the
    detached diagnostics ``fm``, ``kin`` (unweighted), ``anchor_error`` (N,) = E_b ||e_i||² per anchor (its mean is
    ``fm``) and ``t_mean`` (mean interior time). The maths is :func:`agents.objectives.common.flow_matching_terms`.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys: ``points`` (B, P, 4) observation cloud, ``anchors`` (B, N, 7) ground truth in radians."""

        points: NestedKey = "points"
        anchors: NestedKey = "anchors"

    default_keys = _AcceptedKeys
    out_keys = ["loss_fm", "loss_kin", "fm", "kin", "anchor_error", "t_mean"]

    def __init__(self, model: torch.nn.Module, use_kin: bool = True, kin_weight: float = 1.0, eps: float = 0.05,
                 time_distribution: str = "uniform", *, seed: int = 0, generator: torch.Generator | None = None):
        super().__init__()
        check_choice("time_distribution", time_distribution, TIME_DISTRIBUTIONS)
        if not (isinstance(eps, (int, float)) and 0 < eps < 1):
            raise ValueError(f"eps must be in (0, 1), got {eps!r}")
        self.model = model
        self.use_kin = bool(use_kin)
        self.register_coeff_buffer("kin_weight", check_number("kin_weight", kin_weight, 0))
        self.eps = float(eps)
        self.time_distribution = time_distribution
        self.set_generator(generator if generator is not None else torch.Generator().manual_seed(seed))

    @property
    def in_keys(self):
        return [self.tensor_keys.points, self.tensor_keys.anchors]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def generator(self) -> torch.Generator:
        """The generator x0 and t are drawn from (``get_state`` / ``set_state`` for exact resume)."""
        return self._generator

    def set_generator(self, generator: torch.Generator) -> None:
        if not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        self._generator = generator

    def _feature(self, feature: torch.Tensor | None, points: torch.Tensor | None, batch: int) -> torch.Tensor:
        if (feature is None) == (points is None):
            raise ValueError("pass exactly one of feature (B, F) or points (B, P, 4)")
        if points is not None:
            check_points(points, batch)
            return self.model.encode(points)
        if not isinstance(feature, torch.Tensor) or feature.ndim != 2 or feature.shape[0] != batch:
            raise ValueError(f"feature must be (B={batch}, F), got {getattr(feature, 'shape', type(feature))}")
        return feature

    def per_sample_losses(self, *, x1: torch.Tensor, x0: torch.Tensor, t: torch.Tensor,
                          feature: torch.Tensor | None = None, points: torch.Tensor | None = None,
                          anchor_mask: torch.Tensor | None = None, kin: bool = False) -> torch.Tensor:
        """(B,) per-sample loss Σ_i m_i ||e_i||² / Σ_i m_i on the selected anchors (keyword-only arguments).

        x1 (B, N, 7) normalised clean anchors (its endpoints are the clean q_s / q_g), x0 (B, N, 7) noise and t (B,)
        interior times are given so several evaluations can share them. Conditioning: ``feature`` (B, F) or
        ``points`` (B, P, 4). ``anchor_mask`` (N,) or (B, N) bool selects anchors (None: all N; interior only:
        mask[1:-1] = True). ``kin=True`` adds λ·(the same mean of ||J D e_i||²) when the loss was built with
        ``use_kin``. Differentiable with respect to the model.
        """
        check_anchors(x1, "x1")
        batch, n = x1.shape[:2]
        feat = self._feature(feature, points, batch)
        if anchor_mask is None:
            weight = torch.ones(n, dtype=x1.dtype, device=x1.device)
        else:
            if anchor_mask.dtype != torch.bool or anchor_mask.shape not in ((n,), (batch, n)):
                raise ValueError(f"anchor_mask must be bool (N={n},) or (B, N), got {anchor_mask.dtype} "
                                 f"{tuple(anchor_mask.shape)}")
            if not anchor_mask.any(-1).all():
                raise ValueError("anchor_mask selects no anchor for some sample")
            weight = anchor_mask.to(dtype=x1.dtype, device=x1.device)
        weight = weight.expand(batch, n)
        errors = velocity_errors(self.model, feat, x1, x0, t, self.eps)
        out = anchor_mean(errors.square().sum(-1), weight)
        if kin and self.use_kin:
            out = out + self.kin_weight * (kinematic_errors(errors, x1) * weight).sum(-1) / weight.sum(-1)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        points, anchors = read_inputs(tensordict, self.in_keys)
        check_anchors(anchors, "anchors")
        check_points(points, anchors.shape[0])
        out = flow_matching_terms(self.model, self.model.encode(points), normalize_joints(anchors), self._generator,
                                  eps=self.eps, time_distribution=self.time_distribution, use_kin=self.use_kin,
                                  kin_weight=self.kin_weight)
        return TensorDict(out, batch_size=[])
