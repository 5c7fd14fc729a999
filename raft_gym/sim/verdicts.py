"""The verdicts of MπNets' validity rule (:class:`ConfigFlags`, :class:`TrajectoryCheck`, made by
:class:`raft_gym.sim.verifier.BulletVerifier`) and the conversions of its inputs, shared with the renderer:
configurations (:func:`as_configs`) and target poses (:func:`target_matrix`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from raft_gym.scene.primitives import quat_to_rotation

__all__ = ["ConfigFlags", "TrajectoryCheck", "as_configs", "target_matrix"]


@dataclass(frozen=True)
class ConfigFlags:
    """Per-configuration verdicts of N configurations, each (N,): ``scene`` (low AND high detail penetrate),
    ``self`` (high-detail self contact OR spheres), ``limits`` (published limits ± 1e−5 violated), ``depth``
    (m, high-detail penetration where ``scene``, else 0), ``low_contact`` (any low-detail scene penetration or
    filtered self contact: the generator's extra test)."""

    scene: np.ndarray
    self: np.ndarray
    limits: np.ndarray
    depth: np.ndarray
    low_contact: np.ndarray

    @property
    def violation(self) -> np.ndarray:
        return self.scene | self.self | self.limits


@dataclass(frozen=True)
class TrajectoryCheck:
    """Per-waypoint verdicts of a trajectory of H waypoints (:class:`ConfigFlags` as (H,) arrays).

    ``scene_collision``, ``self_collision``, ``joint_limit_violation``, ``low_detail_contact`` (H,) bool and
    ``collision_depth`` (H,) metres. When a ``resolution`` was given, the ``segment_*`` arrays (H−1,) report
    the configurations interpolated strictly between waypoints h and h+1 (linear in joint space, max joint
    step ≤ resolution); otherwise they are None. Joint limits need no segment check: the limits are a box,
    so segments between valid waypoints stay valid.
    """

    scene_collision: np.ndarray
    self_collision: np.ndarray
    joint_limit_violation: np.ndarray
    collision_depth: np.ndarray
    low_detail_contact: np.ndarray
    resolution: float | None = None
    segment_scene_collision: np.ndarray | None = None
    segment_self_collision: np.ndarray | None = None
    segment_collision_depth: np.ndarray | None = None
    segment_low_detail_contact: np.ndarray | None = None

    def _any(self, waypoints: np.ndarray, segments: np.ndarray | None) -> bool:
        return bool(waypoints.any() or (segments is not None and segments.any()))

    @property
    def in_collision(self) -> bool:
        return self._any(self.scene_collision, self.segment_scene_collision)

    @property
    def in_self_collision(self) -> bool:
        return self._any(self.self_collision, self.segment_self_collision)

    @property
    def violates_joint_limits(self) -> bool:
        return bool(self.joint_limit_violation.any())

    @property
    def physical_violation(self) -> bool:
        """A violation of MπNets' evaluator rule (at the waypoints and, if checked, between them)."""
        return self.in_collision or self.in_self_collision or self.violates_joint_limits

    @property
    def generator_violation(self) -> bool:
        """A violation of the generator's rule: the evaluator's, or any low-detail bullet contact."""
        return self.physical_violation or self._any(self.low_detail_contact, self.segment_low_detail_contact)

    @property
    def max_collision_depth(self) -> float:
        depth = float(self.collision_depth.max(initial=0.0))
        if self.segment_collision_depth is not None:
            depth = max(depth, float(self.segment_collision_depth.max(initial=0.0)))
        return depth


def as_configs(q, name: str = "q") -> np.ndarray:
    """(7,) or (H, 7) numpy / torch → (H, 7) float64, validated."""
    if isinstance(q, torch.Tensor):
        q = q.detach().cpu().double().numpy()
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[-1] != 7 or q.shape[0] == 0:
        raise ValueError(f"{name} must have shape (7,) or (H, 7) with H >= 1, got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"{name} contains NaN or inf")
    return q


def target_matrix(target_pose) -> np.ndarray:
    """(4, 4) homogeneous matrix, or (position (3,), quaternion wxyz (4,)) → (4, 4) float64."""
    if isinstance(target_pose, (tuple, list)) and len(target_pose) == 2:
        pos = np.asarray(torch.as_tensor(target_pose[0]).cpu(), dtype=np.float64).reshape(-1)
        quat = np.asarray(torch.as_tensor(target_pose[1]).cpu(), dtype=np.float64).reshape(-1)
        if pos.shape != (3,) or quat.shape != (4,):
            raise ValueError(f"target (position, quaternion) needs shapes (3,), (4,), got {pos.shape}, {quat.shape}")
        if not (np.isfinite(pos).all() and np.isfinite(quat).all()) or np.linalg.norm(quat) < 1e-12:
            raise ValueError("target position / quaternion must be finite and the quaternion non-zero")
        mat = np.eye(4)
        mat[:3, :3], mat[:3, 3] = quat_to_rotation(quat), pos
        return mat
    mat = np.asarray(torch.as_tensor(target_pose).cpu(), dtype=np.float64)
    if mat.shape != (4, 4) or not np.isfinite(mat).all():
        raise ValueError(f"target_pose must be a finite (4, 4) matrix or (position, quaternion), got {mat.shape}")
    if not np.allclose(mat[:3, :3] @ mat[:3, :3].T, np.eye(3), atol=1e-4) or not np.allclose(mat[3], [0, 0, 0, 1]):
        raise ValueError("target_pose is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return mat
