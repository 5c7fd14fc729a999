"""What fine-tuning scores and samples: the problem of a dataset row, the env's reward for anchors of it, and the
policy's samples toward a demonstration's goal (shared by the preference pass and the online methods).

- :class:`DatasetProblems`: dataset index → the row's :class:`~raft_gym.problems.PlanningProblem` (the stored
  ``problem_json`` of shards written by ``raft-gym generate``, exact replay; rebuilt from the row otherwise).
- :class:`RewardScorer`: the env's own step computation on the TRUE scene (privileged, training only):
  :func:`raft_gym.engine.score_anchors` (anchor 0 pinned to q_start, spline to ``num_waypoints``, reward =
  sphere-model signed clearance d_min in metres, and the env's info flags), exactly what
  :class:`~raft_gym.envs.vector_env.PlanningVectorEnv` ``.step`` returns for the same problems and actions;
  each scored candidate is one env reward evaluation.
- :func:`demo_goal_samples`: flow samples from q_start to the demonstration's own goal configuration (no IK).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from agents.data import DemoDataset
from agents.flow import sample_anchors
from raft_gym import engine
from raft_gym.problems import PlanningProblem, matrix_to_quat
from raft_gym.robot import JOINT_LIMITS, fk
from raft_gym.scene.primitives import Cuboid, Cylinder
from raft_gym.validate import check_choice, check_int

__all__ = ["FALLBACK_TARGET_SIDE", "DatasetProblems", "RewardScorer", "demo_goal_samples", "context_indices", "pose7"]

#: m: side of the cube around the goal position used as target volume for rows without a stored problem
FALLBACK_TARGET_SIDE = 0.02


class DatasetProblems:
    """Dataset index → :class:`~raft_gym.problems.PlanningProblem` of a :class:`DemoDataset` row (cached).

    Shards written by ``raft-gym generate`` store each row's problem (compact shards: its geometry, start, goal
    and volumes; HDF5 shards of generator version 1: ``problem_json``): :meth:`DemoDataset.problem` returns it
    (exact replay: its obstacles, q_start, goal, target and negative volumes). Rows without one (original MπNets
    files) get a problem rebuilt from the row: the row's obstacles (padding dropped), q_start, goal = FK of the
    demo's last anchor, and as target volume a cube of side FALLBACK_TARGET_SIDE (2 cm) centred on the goal
    position, which any end-effector within the 1 cm success radius lies in, so ``success`` there is the MπNets
    rule without its target / negative-volume terms; scene / problem type fall back to the first known names when
    the file stores none (they only pick a render camera)."""

    def __init__(self, dataset: DemoDataset):
        self.dataset = dataset
        self._cache: dict[int, PlanningProblem] = {}

    def __getitem__(self, index: int) -> PlanningProblem:
        index = int(index)
        if index not in self._cache:  # DemoDataset.problem checks the range
            self._cache[index] = self.dataset.problem(index) or self._rebuild(index)
        return self._cache[index]

    def get(self, indices) -> list[PlanningProblem]:
        return [self[i] for i in np.asarray(indices).reshape(-1).tolist()]

    def _rebuild(self, index: int) -> PlanningProblem:
        from raft_gym.problems import PROBLEM_TYPES
        from raft_gym.scene.scenes import SCENE_TYPES

        idx = torch.tensor([index], device=self.dataset.device)
        p = self.dataset.primitives(idx).to("cpu", torch.float64)
        obstacles = [Cuboid(p.cuboid_centers[0, i].numpy(), p.cuboid_dims[0, i].numpy(), p.cuboid_quats[0, i].numpy())
                     for i in torch.nonzero(p.cuboid_mask[0]).flatten().tolist()]
        obstacles += [Cylinder(p.cylinder_centers[0, i].numpy(), float(p.cylinder_radii[0, i]),
                               float(p.cylinder_heights[0, i]), p.cylinder_quats[0, i].numpy())
                      for i in torch.nonzero(p.cylinder_mask[0]).flatten().tolist()]
        td = self.dataset.batch(idx, torch.Generator(device=self.dataset.device).manual_seed(0))
        anchors = td["anchors"][0].to("cpu", torch.float64)
        goal = fk(anchors[-1]).numpy()
        scene, kind = int(td["scene_type"][0]), int(td["problem_type"][0])
        return PlanningProblem(scene_type=SCENE_TYPES[max(scene, 0)], problem_type=PROBLEM_TYPES[max(kind, 0)],
                               seed=0, obstacles=obstacles, q_start=anchors[0].numpy(), goal_pose=goal,
                               target_volume=Cuboid(goal[:3, 3], np.full(3, FALLBACK_TARGET_SIDE)),
                               info={"rebuilt_from_dataset_row": index})


class RewardScorer:
    """The env's reward and info for anchors of given problems: ``score(anchors (M, N, 7), problems (M,))`` →
    dict of (M,) numpy arrays with the keys of ``raft_gym.engine.INFO_DTYPES`` plus ``start_pin_error`` and
    ``reward`` (float64, :func:`raft_gym.engine.reward` in mode ``reward``: d_min, or d_min − 10 m on a
    joint-limit / self-collision violation; :func:`raft_gym.engine.score_anchors` with one verifier kept open).
    ``evaluations`` counts the reward evaluations done."""

    def __init__(self, verify: str = "spheres", num_waypoints: int = 50, device: torch.device | str = "cpu",
                 reward: str = "clearance"):
        self.verify = check_choice("verify", verify, engine.VERIFY_MODES)
        self.reward = check_choice("reward", reward, engine.REWARD_MODES)
        self.num_waypoints = check_int("num_waypoints", num_waypoints, 2)
        self.device = torch.device(device)
        self.evaluations = 0
        self._verifier = engine.SceneVerifier()

    def score(self, anchors, problems: Sequence[PlanningProblem]) -> dict[str, np.ndarray]:
        out = engine.score_anchors(problems, anchors, self.verify, self.num_waypoints, self._verifier, self.device)
        out["reward"] = engine.reward(out, self.reward)
        self.evaluations += len(problems)
        return out

    def close(self) -> None:
        self._verifier.close()


@torch.no_grad()
def demo_goal_samples(model, points: torch.Tensor, q_start: torch.Tensor, q_goal: torch.Tensor, samples: int,
                      num_steps: int = 2, generator: torch.Generator | None = None, eps: float = 0.05) -> torch.Tensor:
    """(B·S, N, 7) anchors: S = ``samples`` flow samples per context (rows b·S … b·S + S − 1 belong to context b)
    from q_start (B, 7) to q_goal (B, 7), each cloud (B, P, 4) encoded once; interior anchors clipped to the joint
    limits as the planner does (the endpoints are exact copies)."""
    feature = model.encode(points).repeat_interleave(samples, 0)
    anchors = sample_anchors(model, feature, q_start.repeat_interleave(samples, 0),
                             q_goal.repeat_interleave(samples, 0), num_steps, generator=generator, eps=eps)
    lim = JOINT_LIMITS.to(anchors.device, anchors.dtype)
    anchors[:, 1:-1] = torch.minimum(torch.maximum(anchors[:, 1:-1], lim[:, 0]), lim[:, 1])
    return anchors


def context_indices(num_items: int, stride: int, offset: int = 0, limit: int | None = None) -> np.ndarray:
    """Dataset indices offset, offset + stride, … (< num_items), at most ``limit`` of them."""
    idx = np.arange(offset, num_items, stride, dtype=np.int64)
    return idx if limit is None else idx[:limit]


def pose7(goal_pose: torch.Tensor) -> np.ndarray:
    """(B, 4, 4) poses → (B, 7) xyz + wxyz float32 (the env's ``goal_pose`` observation)."""
    g = goal_pose.detach().cpu().double().numpy()
    return np.stack([np.concatenate([m[:3, 3], matrix_to_quat(m[:3, :3])]) for m in g]).astype(np.float32)
