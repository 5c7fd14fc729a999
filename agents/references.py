"""The reference planners of ``raft-gym evaluate``: planners of dense paths, and a dense plan as an env action.

* :class:`PointCloudOMPLAgent` (``pointcloud_ompl``) — a classical planner that sees only the observation;
* :class:`DenseExpertAgent` (``expert``) — PRIVILEGED: the global expert on the TRUE scene;
* :class:`DenseHybridAgent` (``hybrid_expert``) — PRIVILEGED: the hybrid expert on the TRUE scene.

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

from agents.baselines import BaselineAgent, PrivilegedAgent, batched_observation
from raft_gym.geometry.spline import subsample_arc_length
from raft_gym.problems import PlanningProblem
from raft_gym.robot import JOINT_LIMITS

__all__ = ["DENSE_WAYPOINTS", "DensePlan", "dense_action", "PointCloudOMPLAgent", "DenseExpertAgent",
           "DenseHybridAgent"]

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
        q_start = batched_observation(obs, "q_start", 7)
        goal = batched_observation(obs, "goal_pose", 7)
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


class _DenseReference(PrivilegedAgent):
    """A privileged planner of dense paths: ``self.expert`` an ``expert_class`` of :mod:`raft_gym.experts`
    (``planner`` within ``time_limit`` s, 50 waypoints); ``plan`` → DensePlans, ``predict_action`` their
    anchors."""

    expert_class = "GlobalExpert"

    def __init__(self, num_anchors: int = DENSE_WAYPOINTS, seed: int = 0, env=None, planner: str = "rrtconnect",
                 time_limit: float = 2.0, device: str | torch.device = "cpu"):
        super().__init__(num_anchors, seed, env)
        from raft_gym import experts

        self.expert = getattr(experts, self.expert_class)(planner=planner, time_limit=time_limit, seed=seed,
                                                          device=device, num_waypoints=DENSE_WAYPOINTS)

    def predict_action(self, obs: dict, problems: list[PlanningProblem] | None = None) -> np.ndarray:
        return np.stack([p.anchors for p in self.plan(obs, problems)])


class DenseExpertAgent(_DenseReference):
    """PRIVILEGED reference: :class:`raft_gym.experts.GlobalExpert` on the TRUE scene (RRTConnect, its verified
    trajectory of 50 waypoints, the sampler's ``q_goal`` when the problem has one, else collision-free IK on the
    true scene). Unlike :class:`agents.baselines.ExpertAgent` (the expert as an 8-anchor sequence with a
    straight-line fallback) the env scores the expert's own dense path, and a failure stays a failure."""

    name = "expert"

    def plan(self, obs: dict, problems: list[PlanningProblem] | None = None) -> list[DensePlan]:
        q_start = batched_observation(obs, "q_start", 7)
        out = []
        for b, problem in enumerate(self._problems(problems, q_start)):
            t = time.perf_counter()
            result = self.expert.solve(problem, seed=int(self.rng.integers(2**31)))
            traj = result.trajectory if result.success else None
            out.append(DensePlan(dense_action(traj, q_start[b], self.num_anchors), bool(result.success),
                                 {**{k: float(v) for k, v in result.timings.items()},
                                  "total": time.perf_counter() - t}, result.reason))
        return out


class DenseHybridAgent(_DenseReference):
    """PRIVILEGED reference: :class:`raft_gym.experts.HybridExpert` on the TRUE scene (task-space plan to the
    goal pose within ``time_limit`` s (``raft-gym evaluate --hybrid-time-limit``, default 5), tracked by the batched reactive controller, retimed and verified: its
    50 waypoints; a rejected demo is the no-motion plan). One batched ``solve_batch`` call per observation
    batch; a plan's ``total`` time is the batch's wall time / batch size."""

    name = "hybrid_expert"
    expert_class = "HybridExpert"

    def plan(self, obs: dict, problems: list[PlanningProblem] | None = None) -> list[DensePlan]:
        q_start = batched_observation(obs, "q_start", 7)
        problems = self._problems(problems, q_start)
        t = time.perf_counter()
        results = self.expert.solve_batch(problems, [int(self.rng.integers(2**31)) for _ in problems])
        share = (time.perf_counter() - t) / len(problems)
        return [DensePlan(dense_action(r.trajectory if r.success else None, q_start[b], self.num_anchors),
                          bool(r.success), {**{k: float(v) for k, v in r.timings.items()}, "total": share}, r.reason)
                for b, r in enumerate(results)]
