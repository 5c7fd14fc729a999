"""Reference agents for ``RaftGym/FrankaPlanning-v0``: a floor, a classical baseline and a privileged reference.

All share one interface, usable with the single env (add a batch axis) and :class:`PlanningVectorEnv` directly:

    agent.reset(seed)                                   # restart the agent's random stream
    actions = agent.predict_action(obs)                 # obs: dict of batched numpy arrays → (B, num_anchors, 7)

``obs`` holds at least ``q_start`` (B, 7) and ``goal_pose`` (B, 7) = xyz + unit quaternion (w, x, y, z) (the env's
observation; ``points`` is ignored by all three). Actions are float32 radians; anchor 0 is always the observed
q_start (the env pins it anyway) and every anchor lies in the real joint limits :data:`raft_gym.robot.JOINT_LIMITS`.

What each agent sees:

* :class:`RandomAnchorAgent` — only ``q_start``. Anchors 1 … N−1 uniform in the joint limits: the floor.
* :class:`StraightLineIKAgent` — only ``q_start`` and ``goal_pose``. Multi-solution IK of the observed goal pose
  (K solutions, reference q_start), optionally filtered by the robot's *self*-collision spheres (a property of q
  alone, no scene), the one closest to q_start in joint space is the goal (the paper's "1 IK" regime); anchors
  evenly spaced on the joint-space segment q_start → q_goal (the spline through them is that segment).
* :class:`PrivilegedIKAgent` — PRIVILEGED: reads the TRUE scene primitives (``env.unwrapped.problems`` or a
  ``problems`` list) and the sampler's goal configuration ``q_goal``. IK solutions are filtered by the true scene
  (sphere model) and self collision; for every goal it scores the straight segment and single-via-point paths
  (vias: the neutral configuration and Gaussian perturbations of the segment's midpoint) by the true sphere-model
  d_min of their spline, and returns the best one free of self collision and joint-limit violation. An upper
  reference for what the anchor representation allows, not a planner an agent could deploy.
* :class:`ExpertAgent` — PRIVILEGED: the OMPL global expert (:class:`raft_gym.experts.GlobalExpert`) plans on the
  TRUE scene; its verified 50-waypoint trajectory is subsampled to ``num_anchors`` anchors at uniform arc length
  (the same operator that makes training data), so the env scores the expert *as an anchor sequence*. Where the
  expert fails, it falls back to the straight segment to the problem's ``q_goal``.
"""
from __future__ import annotations

import numpy as np
import torch

from raft_gym.geometry.clearance import config_clearance
from raft_gym.geometry.sdf import prepare_scene
from raft_gym.geometry.spline import interpolate, subsample_arc_length
from raft_gym.problems import PlanningProblem
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, within_limits
from raft_gym.robot.ik import solve_ik
from raft_gym.robot.spheres import self_collision
from raft_gym.scene.primitives import Primitives, quat_to_matrix
from raft_gym.validate import check_int

__all__ = ["BaselineAgent", "RandomAnchorAgent", "StraightLineIKAgent", "PrivilegedIKAgent", "AGENTS",
           "batched_observation", "goal_matrices", "segment_anchors", "via_anchors"]

_LO, _HI = JOINT_LIMITS[:, 0].numpy(), JOINT_LIMITS[:, 1].numpy()


def batched_observation(obs, key: str, width: int) -> np.ndarray:
    """``obs[key]`` of a batched env observation as (B, width) float64; ValueError naming the key when ``obs`` is
    not a dict holding it, the entry is not batched (the single env's needs a batch axis) or not finite."""
    if not isinstance(obs, dict) or key not in obs:
        raise ValueError(f"obs must be a dict with a {key!r} entry (the env's observation), got "
                         f"{sorted(obs) if isinstance(obs, dict) else type(obs).__name__}")
    x = np.asarray(obs[key], dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != width:
        raise ValueError(f"obs[{key!r}] must be batched, shape (B, {width}), got {x.shape} (add a batch axis for "
                         f"the single env)")
    if not np.isfinite(x).all():
        raise ValueError(f"obs[{key!r}] contains NaN or inf")
    return x


def goal_matrices(goal_pose7: np.ndarray) -> torch.Tensor:
    """(B, 7) xyz + quaternion (w, x, y, z) → (B, 4, 4) float64 poses (the quaternion is renormalised: the
    observation is float32)."""
    pose = torch.as_tensor(goal_pose7, dtype=torch.float64)
    norm = torch.linalg.vector_norm(pose[:, 3:], dim=-1, keepdim=True)
    if (norm < 0.5).any() or (norm > 1.5).any():
        raise ValueError(f"goal_pose quaternions must be unit (w, x, y, z), got norms {norm.flatten().tolist()}")
    out = torch.eye(4, dtype=torch.float64).repeat(pose.shape[0], 1, 1)
    out[:, :3, :3] = quat_to_matrix(pose[:, 3:] / norm)
    out[:, :3, 3] = pose[:, :3]
    return out


def segment_anchors(q_start: np.ndarray, q_goal: np.ndarray, num_anchors: int) -> np.ndarray:
    """(..., N, 7): N anchors evenly spaced on the joint-space segment q_start → q_goal (both (..., 7))."""
    s = np.linspace(0.0, 1.0, num_anchors)[:, None]
    return q_start[..., None, :] + s * (q_goal - q_start)[..., None, :]


def via_anchors(q_start: np.ndarray, via: np.ndarray, q_goal: np.ndarray, num_anchors: int) -> np.ndarray:
    """(..., N, 7): anchors on the polyline q_start → via → q_goal with the via itself an anchor, at index
    m = clip(round((N−1)·L₁/(L₁+L₂)), 1, N−2) (L₁, L₂ the joint-space segment lengths), the others evenly spaced
    on each segment. Needs N ≥ 3."""
    n = check_int("num_anchors", num_anchors, 3)
    l1 = np.linalg.norm(via - q_start, axis=-1)
    l2 = np.linalg.norm(q_goal - via, axis=-1)
    m = np.clip(np.rint((n - 1) * l1 / np.maximum(l1 + l2, 1e-12)), 1, n - 2)[..., None]  # (..., 1)
    i = np.arange(n, dtype=np.float64)
    first = np.clip(i / m, 0.0, 1.0)[..., None]                       # (..., N, 1) progress on segment 1
    second = np.clip((i - m) / (n - 1 - m), 0.0, 1.0)[..., None]      # progress on segment 2
    return (q_start[..., None, :] + first * (via - q_start)[..., None, :]
            + second * (q_goal - via)[..., None, :])


class BaselineAgent:
    """The interface: ``reset(seed)`` and ``predict_action(obs) -> (B, num_anchors, 7)`` float32."""

    name = "baseline"

    def __init__(self, num_anchors: int = 8, seed: int = 0):
        self.num_anchors = check_int("num_anchors", num_anchors, 2)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart the random stream at ``seed`` (None: the constructor's seed)."""
        if seed is not None:
            self.seed = check_int("seed", seed, 0)
        self.rng = np.random.default_rng(self.seed)

    def predict_action(self, obs: dict) -> np.ndarray:
        raise NotImplementedError

    def _ik_seed(self) -> int:
        return int(self.rng.integers(2**62))


class RandomAnchorAgent(BaselineAgent):
    """Anchor 0 = q_start, anchors 1 … N−1 i.i.d. uniform in the real joint limits (sees only q_start)."""

    name = "random"

    def predict_action(self, obs: dict) -> np.ndarray:
        q_start = batched_observation(obs, "q_start", 7)
        anchors = self.rng.uniform(_LO, _HI, size=(len(q_start), self.num_anchors, 7))
        anchors[:, 0] = q_start
        return anchors.astype(np.float32)


class StraightLineIKAgent(BaselineAgent):
    """IK of the observed goal pose → the solution closest to q_start → N anchors evenly spaced on the segment.

    ``num_ik_solutions`` (K) distinct solutions are requested (:func:`raft_gym.robot.ik.solve_ik`, reference =
    q_start, so they come sorted by joint distance and the first is the closest); with ``self_collision_filter``
    solutions whose self-collision spheres overlap are rejected (no scene information is used). A goal pose
    without any solution gets the no-motion plan (every anchor at q_start).
    """

    name = "straight"

    def __init__(self, num_anchors: int = 8, seed: int = 0, num_ik_solutions: int = 8,
                 self_collision_filter: bool = True):
        super().__init__(num_anchors, seed)
        self.num_ik_solutions = check_int("num_ik_solutions", num_ik_solutions, 1)
        self.self_collision_filter = bool(self_collision_filter)

    def goal_configurations(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        """(B, 7) chosen goal configurations and (B,) bool: an IK solution was found (else q_start)."""
        q_start = batched_observation(obs, "q_start", 7)
        goal = goal_matrices(batched_observation(obs, "goal_pose", 7))
        ik = solve_ik(goal, self.num_ik_solutions, reference=torch.as_tensor(q_start),
                      collision_fn=self_collision if self.self_collision_filter else None, seed=self._ik_seed())
        found = ik.valid[:, 0].numpy()
        return np.where(found[:, None], ik.q[:, 0].numpy(), q_start), found

    def predict_action(self, obs: dict) -> np.ndarray:
        q_start = batched_observation(obs, "q_start", 7)
        q_goal, _ = self.goal_configurations(obs)
        anchors = segment_anchors(q_start, q_goal, self.num_anchors)
        anchors[:, 0] = q_start
        return np.clip(anchors, _LO, _HI).astype(np.float32)


class PrivilegedAgent(BaselineAgent):
    """Base of the agents that read the true problems (``predict_action(obs, problems=…)`` or ``env``)."""

    def __init__(self, num_anchors: int = 8, seed: int = 0, env=None):
        super().__init__(num_anchors, seed)
        self.env = env
        config = getattr(getattr(env, "unwrapped", None), "config", None)
        if config is not None and config.num_anchors != self.num_anchors:
            raise ValueError(f"num_anchors {self.num_anchors} differs from the env's {config.num_anchors}")
        self.env_config = config

    def _problems(self, problems, q_start: np.ndarray) -> list[PlanningProblem]:
        if problems is None:
            if self.env is None:
                raise ValueError(f"{type(self).__name__} needs the true problems: pass problems=… or construct it "
                                 "with env=…")
            env = self.env.unwrapped
            problems = env.problems if hasattr(env, "problems") else [env.problem]
        problems = list(problems)
        if len(problems) != len(q_start) or not all(isinstance(p, PlanningProblem) for p in problems):
            raise ValueError(f"need one PlanningProblem per observation row ({len(q_start)}), got "
                             f"{len(problems)} items")
        true_start = np.stack([p.q_start for p in problems])
        if not np.allclose(true_start, q_start, atol=1e-5):
            raise ValueError("the privileged problems do not match the observation (q_start differs): reset the "
                             "env or pass the problems of this observation")
        return problems


class PrivilegedIKAgent(PrivilegedAgent):
    """PRIVILEGED reference: reads the true scenes. Per problem:

    1. goals = IK solutions of the goal pose (``num_ik_solutions``, reference q_start) that are free of scene
       collision under the sphere model of the TRUE obstacles and of self collision, plus the problem's
       ``q_goal`` when it has one (if none remain: the IK solutions filtered by self collision only);
    2. candidates per goal g: the segment q_start → g and ``num_vias`` single-via paths
       (:func:`via_anchors`) through NEUTRAL and through mid(q_start, g) + σ·ε, ε ~ N(0, I), σ cycling over
       ``via_scales`` (rad), clipped into the joint limits;
    3. every candidate's spline (``num_waypoints``) is scored by the true sphere-model d_min (as the env does,
       float32); the ``num_checked`` best are checked for self collision and joint-limit violation on every
       waypoint, and the best clean one is returned (the best overall when none is clean).

    Problems come from ``predict_action(obs, problems=…)`` or else from ``env.unwrapped.problems`` (vector env)
    / ``env.unwrapped.problem`` (single env) of the ``env`` given at construction; they must match the
    observation's q_start (ValueError otherwise).
    """

    name = "privileged"

    def __init__(self, num_anchors: int = 8, seed: int = 0, env=None, num_waypoints: int | None = None,
                 num_ik_solutions: int = 8, num_vias: int = 12, via_scales: tuple[float, ...] = (0.25, 0.5, 1.0),
                 num_checked: int = 8):
        super().__init__(num_anchors, seed, env)
        if num_waypoints is None:
            num_waypoints = self.env_config.num_waypoints if self.env_config is not None else 50
        self.num_waypoints = check_int("num_waypoints", num_waypoints, 2)
        self.num_ik_solutions = check_int("num_ik_solutions", num_ik_solutions, 1)
        self.num_vias = check_int("num_vias", num_vias, 0) if self.num_anchors >= 3 else 0
        if not via_scales or any(not np.isfinite(s) or s <= 0 for s in via_scales):
            raise ValueError(f"via_scales must be positive finite radii (rad), got {via_scales!r}")
        self.via_scales = tuple(float(s) for s in via_scales)
        self.num_checked = check_int("num_checked", num_checked, 1)

    def _goals(self, problem: PlanningProblem, seed: int) -> np.ndarray:
        """(G, 7) goal configurations of one problem (step 1), G ≥ 1 (q_start if nothing reaches the pose)."""
        scene = prepare_scene(problem.primitives(torch.float64), torch.float64)
        target = torch.as_tensor(problem.goal_pose)
        start = torch.as_tensor(problem.q_start)
        free = lambda q: (config_clearance(q, scene) < 0) | self_collision(q)  # noqa: E731
        ik = solve_ik(target, self.num_ik_solutions, reference=start, collision_fn=free, seed=seed)
        goals = [g for g in ik.q[0][ik.valid[0]].numpy()]
        if problem.q_goal is not None:
            goals.append(problem.q_goal)
        if not goals:
            ik = solve_ik(target, self.num_ik_solutions, reference=start, collision_fn=self_collision, seed=seed)
            goals = [g for g in ik.q[0][ik.valid[0]].numpy()] or [problem.q_start]
        return np.stack(goals)

    def _candidates(self, q_start: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """(C, N, 7) anchor sequences of one problem (step 2), C = G · (1 + num_vias)."""
        out = [segment_anchors(q_start, goals, self.num_anchors)]
        if self.num_vias:
            scales = np.resize(np.array(self.via_scales), self.num_vias - 1)[None, :, None]
            mid = (q_start + goals)[:, None] / 2
            noise = self.rng.standard_normal((len(goals), self.num_vias - 1, 7))
            vias = np.concatenate([np.broadcast_to(NEUTRAL.numpy(), (len(goals), 1, 7)), mid + scales * noise], 1)
            vias = np.clip(vias, _LO, _HI)
            out.append(via_anchors(q_start, vias, goals[:, None], self.num_anchors).reshape(-1, self.num_anchors, 7))
        return np.concatenate(out)

    def predict_action(self, obs: dict, problems: list[PlanningProblem] | None = None) -> np.ndarray:
        q_start = batched_observation(obs, "q_start", 7)
        problems = self._problems(problems, q_start)
        cands = [self._candidates(p.q_start, self._goals(p, self._ik_seed())) for p in problems]
        width = max(len(c) for c in cands)
        padded = np.stack([np.concatenate([c, np.repeat(c[:1], width - len(c), 0)]) for c in cands])
        anchors = torch.as_tensor(padded)                                      # (B, C, N, 7) float64
        traj = interpolate(anchors, self.num_waypoints)                        # (B, C, H, 7)
        scenes = Primitives.stack([p.primitives() for p in problems])
        d_min = config_clearance(traj.float(), scenes).amin(-1)                # (B, C), as the env scores it
        k = min(self.num_checked, width)
        best = d_min.topk(k, dim=1).indices                                    # (B, k), best first
        rows = torch.arange(len(problems))[:, None]
        top = traj[rows, best]                                                 # (B, k, H, 7)
        clean = ~self_collision(top.float()).any(-1) & within_limits(top).all(-1)
        first = torch.where(clean.any(1), clean.float().argmax(1), torch.zeros_like(clean[:, 0], dtype=torch.long))
        choice = padded[np.arange(len(problems)), best[rows[:, 0], first].numpy()]
        choice[:, 0] = q_start
        return np.clip(choice, _LO, _HI).astype(np.float32)


class ExpertAgent(PrivilegedAgent):
    """PRIVILEGED: the OMPL global expert on the true scene, as ``num_anchors`` arc-length anchors (see module doc).

    ``planner`` / ``time_limit`` go to :class:`raft_gym.experts.GlobalExpert`; ``failures`` counts the problems
    where the expert found no verified plan since the last :meth:`reset` (those get the straight segment).
    """

    name = "expert"

    def __init__(self, num_anchors: int = 8, seed: int = 0, env=None, planner: str = "rrtconnect",
                 time_limit: float = 5.0):
        super().__init__(num_anchors, seed, env)
        from raft_gym.experts import GlobalExpert

        self.expert = GlobalExpert(planner=planner, time_limit=time_limit, seed=seed)
        self.failures = 0

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.failures = 0

    def predict_action(self, obs: dict, problems: list[PlanningProblem] | None = None) -> np.ndarray:
        q_start = batched_observation(obs, "q_start", 7)
        out = []
        for problem in self._problems(problems, q_start):
            result = self.expert.plan(problem, seed=int(self.rng.integers(2**31)))
            if result is None or not result.success:
                self.failures += 1
                goal = problem.q_goal if problem.q_goal is not None else problem.q_start
                out.append(segment_anchors(problem.q_start, goal, self.num_anchors))
            else:
                out.append(subsample_arc_length(torch.as_tensor(result.trajectory), self.num_anchors).numpy())
        actions = np.stack(out)
        actions[:, 0] = q_start
        return np.clip(actions, _LO, _HI).astype(np.float32)


#: name → agent class, as the evaluation script names them
AGENTS = {cls.name: cls for cls in (RandomAnchorAgent, StraightLineIKAgent, PrivilegedIKAgent, ExpertAgent)}
