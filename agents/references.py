"""Dense-path reference agents for the evaluation: a classical planner that sees only the observation, and the
shared representation of a dense plan as an env action.

Classical planners output dense paths, not anchors. An env made with ``num_anchors == num_waypoints`` (50)
scores such a path exactly: the spline's weight matrix is then the identity (every anchor is a waypoint,
reproduced bit-exactly, :mod:`raft_gym.geometry.spline`), so the env checks precisely the planner's 50
waypoints — no re-fit, no subsampling. :func:`dense_action` makes that action; with another ``num_anchors``
the path is subsampled at uniform arc length (the operator that makes training anchors).

A planner that finds no path returns the no-motion plan (every waypoint at q_start): the robot stays where it
is, which can never satisfy the goal (the problems' goal poses are away from the start), so the env scores a
failure; :attr:`DensePlan.found` is False and the evaluation counts its one candidate as infeasible.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from agents.baselines import BaselineAgent, _batched
from raft_gym.geometry.spline import subsample_arc_length
from raft_gym.robot import JOINT_LIMITS

__all__ = ["DENSE_WAYPOINTS", "DensePlan", "dense_action", "PointCloudOMPLAgent"]

DENSE_WAYPOINTS = 50
_LO, _HI = JOINT_LIMITS[:, 0].numpy(), JOINT_LIMITS[:, 1].numpy()


@dataclass
class DensePlan:
    """One problem's plan: ``anchors`` (N, 7) float64, the env action row; ``found`` whether the planner
    returned a path; ``timings`` seconds ({"total": …} at least); ``reason`` of a failure."""

    anchors: np.ndarray
    found: bool
    timings: dict = field(default_factory=dict)
    reason: str | None = None


def dense_action(trajectory: np.ndarray | None, q_start: np.ndarray, num_anchors: int) -> np.ndarray:
    """(N, 7) float64 action of a dense path (H, 7) (None: the no-motion plan at q_start): the path itself
    when H = N, else its uniform-arc-length subsample; anchor 0 set to q_start, clipped into the joint
    limits (a planner's path already lies inside them)."""
    if trajectory is None:
        out = np.repeat(q_start[None].astype(np.float64), num_anchors, 0)
    else:
        traj = np.asarray(trajectory, dtype=np.float64)
        out = traj.copy() if len(traj) == num_anchors else \
            subsample_arc_length(torch.as_tensor(traj), num_anchors).numpy()
    out[0] = q_start
    return np.clip(out, _LO, _HI)


class PointCloudOMPLAgent(BaselineAgent):
    """The classical reference that sees only what the learned planner sees: the observed points, q_start and
    the goal pose. Per problem, :class:`raft_gym.experts.pointcloud_expert.PointCloudExpert` (OMPL RRTConnect
    in joint space, validity from the geometry reconstructed from the observed obstacle points and the robot's
    collision spheres, goal by IK of the observed pose, ``time_limit`` s, simplified, 50 waypoints).

    ``plan(obs)`` → one :class:`DensePlan` per row; ``predict_action(obs)`` → (B, num_anchors, 7) float64
    (float64 so that the env's spline reproduces the waypoints bit-exactly). ``expert_kwargs`` go to the
    expert. Problems are planned one after another; each gets its own OMPL seed from the agent's stream.
    """

    name = "pointcloud_ompl"

    def __init__(self, num_anchors: int = DENSE_WAYPOINTS, seed: int = 0, time_limit: float = 1.0,
                 device: str | torch.device = "cpu", **expert_kwargs):
        super().__init__(num_anchors, seed)
        from raft_gym.experts.pointcloud_expert import PointCloudExpert

        self.expert = PointCloudExpert(time_limit=time_limit, device=device, seed=seed,
                                       num_waypoints=DENSE_WAYPOINTS, **expert_kwargs)

    def plan(self, obs: dict) -> list[DensePlan]:
        q_start = _batched(obs, "q_start", 7)
        goal = _batched(obs, "goal_pose", 7)
        points = np.asarray(obs.get("points")) if isinstance(obs, dict) else None
        if points is None or points.ndim != 3 or points.shape[0] != len(q_start) or points.shape[2] != 4:
            raise ValueError(f"obs['points'] must be batched (B, P, 4) with B = {len(q_start)}, got "
                             f"{None if points is None else points.shape}")
        out = []
        for b in range(len(q_start)):
            t = time.perf_counter()
            result = self.expert.solve((points[b], q_start[b], goal[b]), seed=int(self.rng.integers(2**31)))
            traj = result.trajectory if result.success else None
            out.append(DensePlan(dense_action(traj, q_start[b], self.num_anchors), bool(result.success),
                                 {**{k: float(v) for k, v in result.timings.items()},
                                  "total": time.perf_counter() - t}, result.reason))
        return out

    def predict_action(self, obs: dict) -> np.ndarray:
        return np.stack([p.anchors for p in self.plan(obs)])

