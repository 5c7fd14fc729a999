"""The world's scoring engine: what the env computes for a plan, usable without an env.

Agents and outside users import this module (never ``raft_gym.envs.common``) to score candidate anchor
sequences exactly as ``RaftGym/FrankaPlanning-v0`` does, to reach the bundled splits and to render a plan.

**A plan.** Anchors A = (a₀, …, a_{N−1}) ∈ ℝ^{N×7} (rad). Anchor a₀ is pinned to the problem's q_start and
the natural cubic spline through the anchors gives the dense trajectory τ_A(t), t = 1 … H (H = ``num_waypoints``,
:func:`raft_gym.geometry.spline.interpolate`); ``start_pin_error`` = ‖a₀ − q_start‖₂ (rad) of the anchor as
sent. :func:`trajectories` does both for a batch.

**The reward** is the paper's signed clearance (its eq. ``dmin``), for both ``verify`` modes:

    d_min(A) = min_{t ∈ {1, …, H}} sd(R(τ_A(t)), E)

with R the robot's conservative collision-sphere model and E the TRUE scene primitives
(:func:`raft_gym.geometry.clearance.min_clearance`, metres; negative = penetration depth). It is
``info["min_clearance"]`` (float32) and, with ``reward="clearance"`` (the default), the step's reward. Signed
clearance alone does not see the joint limits or self collisions, so a policy tuned on it may trade them for
clearance; ``reward="rule"`` (:func:`reward`) is d_min − RULE_PENALTY (10 m) for a candidate that violates the
joint limits or self-collides (``info["joint_limit_violation"]`` / ``info["self_collision"]``), d_min otherwise:
every such candidate ranks below every candidate of its problem that respects both.

**The validity rule** (MπNets' evaluator, benchmark spec §6.3), ``verify`` one of :data:`VERIFY_MODES`:

* ``"bullet"``: :meth:`raft_gym.sim.BulletVerifier.evaluate` at the H waypoints: scene collision when the low-
  AND the high-detail bullet Franka penetrate an obstacle; self collision when the high-detail bullet model OR
  MπNets' self-collision spheres say so; joint limits = the published ones ± 1e-5. One verifier per
  :class:`SceneVerifier`, reused, looped over the batch.
* ``"spheres"`` (fully batched, fast; an approximation of the scene term only): ``collision`` ⇔ d_min < 0 (our
  conservative spheres: every bullet collision is one, some near misses too); ``self_collision`` = MπNets'
  self-collision spheres; ``joint_limit_violation`` as the rule.

Then, with p / R the gripper pose of FK(τ_A(H)) and p* / R* the goal's, ``success`` ⇔ ‖p − p*‖ < 1 cm, the
rotation angle of Rᵀ R* < 15°, p inside the target volume and outside the negative volumes (those not containing
the target), and no collision / self collision / limit violation at any waypoint; ``success_robometrics`` ⇔
position < 1 cm and no violation; ``success_dense`` ⇔ ``success`` and the same violation terms hold on the
straight joint-space segments between waypoints, sampled every 0.01 rad. Feasibility (the paper's) ⇔ no
collision, no self collision, no limit violation (reaching the goal not required).

**Outputs.** :func:`score` and :func:`score_anchors` return one (B,) numpy array per key of
:data:`INFO_DTYPES` (the env's step info, in that dtype), ``start_pin_error`` only from :func:`score_anchors`.

**Problems.** :func:`resolve_split` maps a bundled split name (:data:`BUNDLED_SPLITS`, checksum verified) or a
problems file to its path (load it with :func:`raft_gym.problems.load_problems`); :class:`ProblemBatch` holds
B problems as the tensors the scores need. The observation an agent sees is the env's
(``env.reset()``); the problem behind it is privileged: ``env.unwrapped.problem``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from raft_gym.data.splits import BundledSplits
from raft_gym.geometry.spline import interpolate
from raft_gym.problems import PlanningProblem
from raft_gym.robot import fk, within_limits
from raft_gym.scene.primitives import Primitives
from raft_gym.sim.verifier import orientation_error_deg

__all__ = ["VERIFY_MODES", "INFO_DTYPES", "SUCCESS_POSITION", "SUCCESS_ORIENTATION", "SCORE_CHUNK",
           "BUNDLED_SPLITS", "resolve_split", "ProblemBatch", "SceneVerifier", "check_actions", "trajectories",
           "score", "score_anchors", "feasible", "reward", "REWARD_MODES", "RULE_PENALTY", "render_image"]

VERIFY_MODES = ("bullet", "spheres")
REWARD_MODES = ("clearance", "rule")
#: m subtracted from d_min (``reward="rule"``) for a candidate that violates the joint limits or self-collides: d_min
#: spans far less than 10 m within one scene, so such a candidate ranks below every candidate of its problem that
#: respects both, and among themselves the violators keep their clearance order
RULE_PENALTY = 10.0
SUCCESS_POSITION, SUCCESS_ORIENTATION = 0.01, 15.0  # m, deg (benchmark spec §6.3)
SCORE_CHUNK = 16  # trajectories per batched clearance / self-collision / FK call (bounds their temporaries)

#: info keys of a step, in order, with their numpy dtypes (numpy scalars in the single env, arrays in the vector env)
INFO_DTYPES = {
    "min_clearance": np.float32, "success": np.bool_, "success_dense": np.bool_, "success_robometrics": np.bool_,
    "collision": np.bool_,
    "self_collision": np.bool_, "joint_limit_violation": np.bool_, "position_error": np.float32,
    "orientation_error": np.float32, "in_target_volume": np.bool_, "in_negative_volume": np.bool_,
    "ee_path_length": np.float32, "start_pin_error": np.float32,
}

#: bundled split name → problems file (a live view of the registry ``raft_gym/data/splits/index.json``)
BUNDLED_SPLITS = BundledSplits()


def resolve_split(name_or_path: str | os.PathLike) -> Path:
    """A bundled split name (:func:`raft_gym.data.splits.available_splits`; its checksum is verified) or a path
    to a problems file (:func:`raft_gym.problems.save_problems`) → its path."""
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise ValueError(f"split must be a split name or a path, got {type(name_or_path).__name__}")
    if isinstance(name_or_path, str) and name_or_path in BUNDLED_SPLITS:
        return BUNDLED_SPLITS[name_or_path]
    path = Path(name_or_path)
    if path.is_file():
        return path
    if path.is_dir():
        raise ValueError(f"split {str(name_or_path)!r} is a directory, not a problems file")
    raise ValueError(f"unknown split {str(name_or_path)!r}; bundled splits: {sorted(BUNDLED_SPLITS)}; "
                     f"or pass a path to a problems file")


class ProblemBatch:
    """The B current problems as torch tensors on ``device``: obstacles (float32, for the clearance), target
    volumes and the negative volumes not containing the target (float64), each as a (B,) Primitives;
    q_start (B, 7) and goal (B, 4, 4) float64. Rows are replaced by :meth:`set` and restacked lazily."""

    def __init__(self, num: int, device):
        self.device = torch.device(device)
        self.problems: list[PlanningProblem | None] = [None] * num
        self._single: list[tuple | None] = [None] * num
        self._stacked: dict | None = None

    def set(self, index: int, problem: PlanningProblem) -> None:
        target = problem.goal_pose[:3, 3]
        negatives = [v for v in problem.negative_volumes if v.sdf(target) > 0]
        self.problems[index] = problem
        self._single[index] = (problem.primitives(), Primitives.from_scene([problem.target_volume], torch.float64),
                               Primitives.from_scene(negatives, torch.float64))
        self._stacked = None

    def tensors(self) -> dict:
        if self._stacked is None:
            if any(p is None for p in self.problems):
                raise ValueError("reset() the env before stepping it")
            dev = self.device
            obstacles, targets, negatives = (Primitives.stack(list(s)).to(dev) for s in zip(*self._single))
            self._stacked = {
                "obstacles": obstacles, "targets": targets, "negatives": negatives,
                "q_start": torch.as_tensor(np.stack([p.q_start for p in self.problems]), device=dev),
                "goal": torch.as_tensor(np.stack([p.goal_pose for p in self.problems]), device=dev),
            }
        return self._stacked


class SceneVerifier:
    """One :class:`~raft_gym.sim.BulletVerifier`, created on first use and reused across problems; its scene is
    switched only when the problem changes. ``close()`` it when done."""

    def __init__(self):
        self._verifier = None
        self._problem = None

    def get(self, problem: PlanningProblem):
        if self._verifier is None:
            from raft_gym.sim import BulletVerifier

            self._verifier = BulletVerifier()
        if problem is not self._problem:
            self._verifier.set_scene(problem.obstacles)
            self._problem = problem
        return self._verifier

    def close(self) -> None:
        if self._verifier is not None:
            self._verifier.close()
        self._verifier = self._problem = None


# ---------------------------------------------------------------------------------------------- plans
def check_actions(actions, shape: tuple[int, ...]) -> np.ndarray:
    """Validate actions of exactly ``shape`` (floating, finite) → float64 numpy; ValueError naming the problem.
    Values outside the action space are allowed (the step flags them)."""
    if isinstance(actions, torch.Tensor):
        actions = actions.detach().cpu().numpy()
    try:
        a = np.asarray(actions)
    except (TypeError, ValueError) as e:
        raise ValueError(f"action is not an array of numbers ({e})") from None
    if a.dtype == object or not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"action must be a floating array of joint angles (rad), got dtype {a.dtype}")
    if a.shape != tuple(shape):
        raise ValueError(f"action must have shape {tuple(shape)} (anchors × 7 joints), got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        where = np.argwhere(bad)[0].tolist()
        raise ValueError(f"action contains NaN or inf (first at index {tuple(where)}: {a[tuple(where)]})")
    return a.astype(np.float64)


def trajectories(anchors: np.ndarray, q_start: torch.Tensor, num_waypoints: int) -> tuple[torch.Tensor, np.ndarray]:
    """Pin anchor 0 of (B, N, 7) anchors to q_start (B, 7) and spline → ((B, H, 7) float64 on q_start's
    device, start pin error ‖a₀ − q_start‖ (B,))."""
    a = torch.as_tensor(anchors, dtype=torch.float64, device=q_start.device)
    pin_error = torch.linalg.vector_norm(a[:, 0] - q_start, dim=-1).cpu().numpy()
    a = torch.cat([q_start[:, None], a[:, 1:]], 1)
    return interpolate(a, num_waypoints), pin_error


# ---------------------------------------------------------------------------------------------- scoring
def _sphere_scores(traj: torch.Tensor, t: dict, rows: slice, flags: bool) -> dict[str, torch.Tensor]:
    """Sphere-model d_min of trajectories (b, H, 7) float64 of batch rows ``rows`` and, with ``flags``, the
    other sphere-model / FK scores."""
    from raft_gym.geometry.clearance import min_clearance
    from raft_gym.robot.spheres import self_collision

    obstacles = t["obstacles"][rows]
    clearance = min_clearance(traj.to(obstacles.dtype), obstacles)
    if not flags:
        return {"min_clearance": clearance}
    poses = fk(traj)                                                                   # (b, H, 4, 4)
    last, goal = poses[:, -1], t["goal"][rows]
    ee = last[:, None, :3, 3]
    steps = poses[:, 1:, :3, 3] - poses[:, :-1, :3, 3]
    return {
        "min_clearance": clearance, "collision": clearance < 0,
        "self_collision": self_collision(traj.to(obstacles.dtype)).any(-1),
        "joint_limit_violation": ~within_limits(traj).all(-1),
        "position_error": torch.linalg.vector_norm(last[:, :3, 3] - goal[:, :3, 3], dim=-1),
        "orientation_error": torch.as_tensor(orientation_error_deg(last[:, :3, :3].cpu().numpy(),
                                                                   goal[:, :3, :3].cpu().numpy())),
        "in_target_volume": _region_sdf(ee, t["targets"][rows]) <= 0,
        "in_negative_volume": _region_sdf(ee, t["negatives"][rows]) <= 0,
        "ee_path_length": torch.linalg.vector_norm(steps, dim=-1).sum(-1),
    }


def _sphere_dense(traj: torch.Tensor, t: dict, success: np.ndarray) -> np.ndarray:
    """(B,) bool: ``success`` AND the sphere terms hold on the straight segments between waypoints, sampled at
    DENSE_RESOLUTION rad (only successful rows are checked; the limits are a box, so segments keep them)."""
    from raft_gym.geometry.clearance import min_clearance
    from raft_gym.robot.spheres import self_collision
    from raft_gym.sim.verifier import DENSE_RESOLUTION, interpolate_segments

    dense = success.copy()
    for b in np.flatnonzero(success):
        inner = torch.as_tensor(interpolate_segments(traj[b].cpu().numpy(), DENSE_RESOLUTION)[0])
        if len(inner):
            obstacles = t["obstacles"][b:b + 1]
            inner = inner.to(obstacles.device, obstacles.dtype)[None]
            dense[b] = bool(min_clearance(inner, obstacles)[0] >= 0) and not bool(self_collision(inner).any())
    return dense


def _region_sdf(points: torch.Tensor, prims: Primitives) -> torch.Tensor:
    """(b,) signed distance of one point per row (b, 1, 3) to the union of that row's volumes (+inf: none)."""
    from raft_gym.geometry.sdf import scene_sdf

    return scene_sdf(points, prims.to(points.device, points.dtype))[:, 0]


_BULLET_KEYS = ("success", "success_dense", "success_robometrics", "collision", "self_collision", "joint_limit_violation",
                "position_error", "orientation_error", "in_target_volume", "in_negative_volume", "ee_path_length")


def score(traj: torch.Tensor, batch: ProblemBatch, verify: str, verifier: SceneVerifier | None = None
          ) -> dict[str, np.ndarray]:
    """Scores (module doc) of trajectories (B, H, 7) float64 of the batch's problems: INFO_DTYPES keys
    except ``start_pin_error``, each a (B,) numpy array. ``verify="bullet"`` needs a ``verifier``."""
    t = batch.tensors()
    spheres = verify == "spheres"
    parts = [_sphere_scores(traj[s:s + SCORE_CHUNK], t, slice(s, s + SCORE_CHUNK), flags=spheres)
             for s in range(0, traj.shape[0], SCORE_CHUNK)]
    out = {k: torch.cat([p[k].reshape(-1).cpu() for p in parts]).numpy() for k in parts[0]}
    if spheres:
        violation = out["collision"] | out["self_collision"] | out["joint_limit_violation"]
        close = out["position_error"] < SUCCESS_POSITION
        out["success"] = (close & (out["orientation_error"] < SUCCESS_ORIENTATION) & out["in_target_volume"]
                          & ~out["in_negative_volume"] & ~violation)
        out["success_robometrics"] = close & ~violation
        out["success_dense"] = _sphere_dense(traj, t, out["success"])
    else:
        qs = traj.cpu().numpy()
        out.update({k: np.zeros(len(qs), INFO_DTYPES[k]) for k in _BULLET_KEYS})
        for b, problem in enumerate(batch.problems):
            res = verifier.get(problem).evaluate(qs[b], problem.goal_pose, problem.target_volume,
                                                 problem.negative_volumes)
            for k in _BULLET_KEYS:
                out[k][b] = res[k]
    return {k: out[k].astype(dtype) for k, dtype in INFO_DTYPES.items() if k != "start_pin_error"}


def score_anchors(problems: Sequence[PlanningProblem], anchors, verify: str = "spheres", num_waypoints: int = 50,
                  verifier: SceneVerifier | None = None, device: str | torch.device = "cpu") -> dict[str, np.ndarray]:
    """The env's step info for anchor sequences (M, N, 7) of ``problems`` (M of them, row m scored against
    problem m; repeat a problem to score M candidates of it): :func:`check_actions`, :func:`trajectories`
    (``num_waypoints``) and :func:`score` → one (M,) numpy array per key of :data:`INFO_DTYPES`, exactly what
    the vector env's ``step`` returns for them. PRIVILEGED (the true scene). ``verify="bullet"`` uses
    ``verifier`` (a temporary one when None)."""
    from raft_gym.validate import check_choice, check_int

    check_choice("verify", verify, VERIFY_MODES)
    check_int("num_waypoints", num_waypoints, 2)
    problems = list(problems)
    shape = np.shape(anchors.detach().cpu() if isinstance(anchors, torch.Tensor) else anchors)
    if len(shape) != 3 or shape[2] != 7 or shape[0] != len(problems) or not problems:
        raise ValueError(f"anchors must have shape (M, N, 7) with M = {len(problems)} problems (M >= 1), got {shape}")
    actions = check_actions(anchors, shape)
    batch = ProblemBatch(len(problems), device)
    for i, problem in enumerate(problems):
        batch.set(i, problem)
    traj, pin_error = trajectories(actions, batch.tensors()["q_start"], num_waypoints)
    own = verifier is None and verify == "bullet"
    verifier = SceneVerifier() if own else verifier
    try:
        out = score(traj, batch, verify, verifier)
    finally:
        if own:
            verifier.close()
    out["start_pin_error"] = pin_error.astype(np.float32)
    return out


def reward(scores: dict[str, np.ndarray], mode: str = "clearance") -> np.ndarray:
    """(M,) float64 reward of :func:`score` / :func:`score_anchors` output (module docstring, "The reward"):
    ``"clearance"`` d_min; ``"rule"`` d_min − RULE_PENALTY where the candidate violates the joint limits or
    self-collides under the rule (a reward that sees the whole rule, not only the scene)."""
    from raft_gym.validate import check_choice

    check_choice("reward", mode, REWARD_MODES)
    value = scores["min_clearance"].astype(np.float64)
    if mode == "rule":
        value = value - RULE_PENALTY * (scores["joint_limit_violation"] | scores["self_collision"])
    return value


def feasible(scores: dict[str, np.ndarray]) -> np.ndarray:
    """(M,) bool of :func:`score` / :func:`score_anchors` output: no scene collision, no self collision, no
    joint-limit violation (the paper's feasibility; reaching the goal is not required)."""
    return ~(scores["collision"] | scores["self_collision"] | scores["joint_limit_violation"])


# ---------------------------------------------------------------------------------------------- rendering
def render_image(verifier: SceneVerifier, problem: PlanningProblem, trajectory: np.ndarray | None) -> np.ndarray:
    """(H, W, 3) uint8: the problem's scene from :func:`~raft_gym.sim.render.default_camera`, the goal pose as
    axes, and the overlay of ``trajectory`` (T, 7) (or the arm at q_start when None)."""
    from raft_gym.sim.render import default_camera, render_rgb, render_trajectory

    camera, v = default_camera(problem.scene_type), verifier.get(problem)
    if trajectory is None:
        return render_rgb(v, problem.q_start, camera, target_pose=problem.goal_pose)
    return render_trajectory(v, trajectory, camera, mode="overlay", target_pose=problem.goal_pose)
