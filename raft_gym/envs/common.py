"""What :class:`~raft_gym.envs.planning_env.PlanningEnv` and :class:`~raft_gym.envs.vector_env.PlanningVectorEnv`
share: the validated configuration, the spaces, where problems come from, the observation and ONE scoring
implementation (the single env is the vector computation at batch size 1).

Scoring of a batch of trajectories τ_b (H, 7) (the spline through the pinned anchors):

* reward = ``min_clearance`` = d_min(τ_b) of :func:`raft_gym.geometry.clearance.min_clearance`: min over
  waypoints of the signed distance between the robot's conservative sphere model and the TRUE scene
  (metres, negative = penetration depth), for both ``verify`` modes;
* ``verify="bullet"`` (default): MπNets' validity rule, :meth:`raft_gym.sim.BulletVerifier.evaluate` (the
  low- AND high-detail bullet Franka for scene collision, high-detail bullet self contacts OR MπNets'
  self-collision spheres, published limits ± 1e-5; success = position error < 1 cm, orientation error < 15°,
  region check, no violation at the waypoints; ``success_dense`` = the same between waypoints at 0.01 rad),
  one reused verifier looped over the batch;
* ``verify="spheres"`` (fully batched, fast, an approximation of the scene term): ``collision`` = d_min < 0
  (our conservative spheres: every bullet collision is one, some near misses too), ``self_collision`` =
  MπNets' self-collision spheres (the rule's sphere term), ``joint_limit_violation`` as the rule, and the
  success rule from FK of the last waypoint; ``success_dense`` checks the same sphere terms on the
  straight segments between waypoints at 0.01 rad.

``start_pin_error`` is ‖a₀ − q_start‖₂ (rad) of the anchor the agent sent before the env pinned it.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from gymnasium import spaces

from raft_gym.data.splits import BundledSplits
from raft_gym.geometry.spline import interpolate
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, load_problems, sample_problem
from raft_gym.robot import JOINT_LIMITS, RobotPointSampler, fk, within_limits
from raft_gym.scene.pointcloud import LABEL_TARGET, observation_points, observation_points_batch
from raft_gym.scene.primitives import Cuboid, Primitives
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.sim.verifier import orientation_error_deg

__all__ = ["SCENES", "PROBLEM_TYPE_CHOICES", "PROBLEM_ORDERS", "VERIFY_MODES", "OBSERVATION_MODES",
           "RENDER_MODES", "NUM_ROBOT_POINTS", "NUM_OBSTACLE_POINTS", "NUM_TARGET_POINTS", "POINT_BOUND",
           "INFO_DTYPES", "BUNDLED_SPLITS", "resolve_split", "UnknownKwargError", "EnvConfig", "observation_space",
           "action_space",
           "ProblemSource", "ProblemBatch", "SceneVerifier", "check_actions", "trajectories", "observe", "score",
           "render_image", "torchrl_info_reader"]

SCENES = (*SCENE_TYPES, "mixed")
PROBLEM_TYPE_CHOICES = (*PROBLEM_TYPES, "mixed")
PROBLEM_ORDERS = ("sequential", "random")
VERIFY_MODES = ("bullet", "spheres")
OBSERVATION_MODES = ("full", "partial")
RENDER_MODES = (None, "rgb_array")
NUM_ROBOT_POINTS, NUM_OBSTACLE_POINTS, NUM_TARGET_POINTS = 2048, 4096, 128
#: m: every observed coordinate lies in [−POINT_BOUND, POINT_BOUND]: obstacles are checked to lie inside, the robot
#: reaches < 1.2 m, and the depth camera (within 3 m of the base) drops returns beyond its far plane (10 m)
POINT_BOUND = 16.0
SUCCESS_POSITION, SUCCESS_ORIENTATION = 0.01, 15.0  # m, deg (benchmark spec §6.3)
OBS_CHUNK = 64  # scenes per batched point-cloud call (bounds its pool-key temporaries)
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
    raise ValueError(f"unknown split {str(name_or_path)!r}; bundled splits: {sorted(BUNDLED_SPLITS)}; "
                     f"or pass a path to a problems file")


def _choice(name: str, value, allowed: Sequence) -> None:
    if not any(value is a or (value == a and type(value) is type(a)) for a in allowed):
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


def _count(name: str, value, minimum: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


class UnknownKwargError(ValueError, TypeError):
    """An env kwarg that does not exist. A ValueError, and a TypeError worded like Python's own
    ("unexpected keyword argument 'x'") so that wrappers probing optional kwargs (TorchRL's ``GymEnv`` tries
    ``frameskip``) recognise it."""


@dataclass(frozen=True)
class EnvConfig:
    """The env kwargs, validated (ValueError naming the kwarg and its valid values)."""

    scene: str = "mixed"
    problem_type: str = "mixed"
    split: str | os.PathLike | None = None
    problem_order: str = "sequential"
    num_anchors: int = 8
    num_waypoints: int = 50
    verify: str = "bullet"
    target_points: bool = False
    observation: str = "full"
    noise: object = None
    render_mode: str | None = None

    def __post_init__(self):
        _choice("scene", self.scene, SCENES)
        _choice("problem_type", self.problem_type, PROBLEM_TYPE_CHOICES)
        _choice("problem_order", self.problem_order, PROBLEM_ORDERS)
        _choice("verify", self.verify, VERIFY_MODES)
        _choice("observation", self.observation, OBSERVATION_MODES)
        _choice("render_mode", self.render_mode, RENDER_MODES)
        object.__setattr__(self, "num_anchors", _count("num_anchors", self.num_anchors, 2))
        object.__setattr__(self, "num_waypoints", _count("num_waypoints", self.num_waypoints, 2))
        if not isinstance(self.target_points, (bool, np.bool_)):
            raise ValueError(f"target_points must be True or False, got {self.target_points!r}")
        object.__setattr__(self, "target_points", bool(self.target_points))
        if self.noise is not None:
            from raft_gym.sim.camera import NoiseModel

            if not isinstance(self.noise, NoiseModel):
                raise ValueError(f"noise must be a raft_gym.sim.camera.NoiseModel or None, got "
                                 f"{type(self.noise).__name__}")
            if self.observation != "partial":
                raise ValueError("noise applies to the depth camera: it needs observation='partial'")
        if self.split is not None:
            resolve_split(self.split)

    @classmethod
    def from_kwargs(cls, **kwargs) -> "EnvConfig":
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(kwargs) - set(valid))
        if unknown:
            named = "; ".join(f"unexpected keyword argument {k!r}" for k in unknown)
            raise UnknownKwargError(f"{named}; valid kwargs: {valid}")
        return cls(**kwargs)

    @property
    def num_points(self) -> int:
        return NUM_ROBOT_POINTS + NUM_OBSTACLE_POINTS + (NUM_TARGET_POINTS if self.target_points else 0)


# ---------------------------------------------------------------------------------------------- spaces
_LIMITS32 = JOINT_LIMITS.numpy().astype(np.float32)


def observation_space(cfg: EnvConfig) -> spaces.Dict:
    """points (P, 4): xyz in ±POINT_BOUND m, label in [0, 2]; q_start (7,) in the real joint limits;
    goal_pose (7,): xyz in ±POINT_BOUND, quaternion (w, x, y, z) components in [−1, 1]."""
    low = np.tile(np.array([-POINT_BOUND] * 3 + [0.0], np.float32), (cfg.num_points, 1))
    high = np.tile(np.array([POINT_BOUND] * 3 + [float(LABEL_TARGET)], np.float32), (cfg.num_points, 1))
    pose = np.array([POINT_BOUND] * 3 + [1.0] * 4, np.float32)
    return spaces.Dict({
        "points": spaces.Box(low, high, dtype=np.float32),
        "q_start": spaces.Box(_LIMITS32[:, 0], _LIMITS32[:, 1], dtype=np.float32),
        "goal_pose": spaces.Box(-pose, pose, dtype=np.float32),
    })


def action_space(cfg: EnvConfig) -> spaces.Box:
    """(num_anchors, 7) joint anchors (rad), bounded by the real joint limits."""
    return spaces.Box(np.tile(_LIMITS32[:, 0], (cfg.num_anchors, 1)), np.tile(_LIMITS32[:, 1], (cfg.num_anchors, 1)),
                      dtype=np.float32)


# ---------------------------------------------------------------------------------------------- problems
def _check_problem(problem, where: str) -> PlanningProblem:
    if not isinstance(problem, PlanningProblem):
        raise ValueError(f"{where} must be a PlanningProblem, got {type(problem).__name__}")
    q = problem.q_start.astype(np.float32)
    if ((q < _LIMITS32[:, 0]) | (q > _LIMITS32[:, 1])).any():
        raise ValueError(f"{where}: q_start {problem.q_start.round(4).tolist()} lies outside the joint limits "
                         f"(the observation space)")
    if (np.abs(problem.goal_pose[:3, 3]) > POINT_BOUND).any():
        raise ValueError(f"{where}: the goal position lies outside ±{POINT_BOUND} m")
    for i, o in enumerate(problem.obstacles):
        reach = np.linalg.norm(o.dims) / 2 if isinstance(o, Cuboid) else np.hypot(o.radius, o.height / 2)
        if (np.abs(o.center) + reach > POINT_BOUND).any():
            raise ValueError(f"{where}: obstacle {i} extends beyond ±{POINT_BOUND} m (the observation space)")
    return problem


class ProblemSource:
    """Problems of an env: sampled procedurally from the env's ``np_random`` (``split=None``) or taken from a
    split file (filtered to ``scene`` / ``problem_type`` unless "mixed") in ``problem_order``.

    Sequential order hands out indices 0, 1, 2, … (cycling) to the envs being reset, in env order; a seeded
    reset restarts it at 0. Random order draws indices uniformly from ``np_random``.
    """

    def __init__(self, cfg: EnvConfig):
        self.cfg = cfg
        self.problems: list[PlanningProblem] | None = None
        self._next = 0
        if cfg.split is not None:
            path = resolve_split(cfg.split)
            problems = load_problems(path)
            kept = [p for p in problems if cfg.scene in ("mixed", p.scene_type)
                    and cfg.problem_type in ("mixed", p.problem_type)]
            if not kept:
                raise ValueError(f"split {str(cfg.split)!r} ({len(problems)} problems) has none with "
                                 f"scene={cfg.scene!r} and problem_type={cfg.problem_type!r}")
            self.problems = [_check_problem(p, f"split {str(cfg.split)!r} problem {i}") for i, p in enumerate(kept)]

    def restart(self) -> None:
        self._next = 0

    def _sample(self, rng: np.random.Generator) -> PlanningProblem:
        scene = SCENE_TYPES[rng.integers(len(SCENE_TYPES))] if self.cfg.scene == "mixed" else self.cfg.scene
        kind = PROBLEM_TYPES[rng.integers(len(PROBLEM_TYPES))] if self.cfg.problem_type == "mixed" \
            else self.cfg.problem_type
        return sample_problem(scene, kind, int(rng.integers(2**62)))

    def _indexed(self, index) -> tuple[PlanningProblem, int]:
        if self.problems is None:
            raise ValueError("options['problem_index'] needs an env made with a split (split=None samples problems)")
        i = _count("options['problem_index']", index, 0)
        if i >= len(self.problems):
            raise ValueError(f"options['problem_index'] {i} is out of range: the split has {len(self.problems)} "
                             f"problems")
        return self.problems[i], i

    def select(self, rng: np.random.Generator, count: int, options: dict) -> list[tuple[PlanningProblem, int]]:
        """(problem, split index or −1) for ``count`` envs. ``options``: "problem" (one PlanningProblem for all),
        "problems" (one per env), "problem_index" (an int for all, or one per env); else drawn."""
        given = [k for k in ("problem", "problems", "problem_index") if k in options]
        if len(given) > 1:
            raise ValueError(f"options may name one of 'problem', 'problems', 'problem_index', got {given}")
        if "problem" in options:
            return [(_check_problem(options["problem"], "options['problem']"), -1)] * count
        if "problems" in options:
            items = list(options["problems"])
            if len(items) != count:
                raise ValueError(f"options['problems'] has {len(items)} problems for {count} envs being reset")
            return [(_check_problem(p, f"options['problems'][{i}]"), -1) for i, p in enumerate(items)]
        if "problem_index" in options:
            idx = options["problem_index"]
            idx = np.asarray(idx).tolist() if isinstance(idx, np.ndarray) else idx
            if isinstance(idx, (list, tuple)):
                if len(idx) != count:
                    raise ValueError(f"options['problem_index'] has {len(idx)} indices for {count} envs being reset")
                return [self._indexed(i) for i in idx]
            return [self._indexed(idx)] * count
        if self.problems is None:
            return [(self._sample(rng), -1) for _ in range(count)]
        if self.cfg.problem_order == "random":
            return [self._indexed(int(i)) for i in rng.integers(len(self.problems), size=count)]
        out = [self._indexed((self._next + k) % len(self.problems)) for k in range(count)]
        self._next = (self._next + count) % len(self.problems)
        return out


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


# ---------------------------------------------------------------------------------------------- actions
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


# ---------------------------------------------------------------------------------------------- observation
class SceneVerifier:
    """One :class:`~raft_gym.sim.BulletVerifier` per env, created on first use and reused across episodes; its
    scene is switched only when the problem changes."""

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


@lru_cache(maxsize=4)
def _sampler(device: str) -> RobotPointSampler:
    return RobotPointSampler(device)


def observe(problems: Sequence[PlanningProblem], rng: np.random.Generator, cfg: EnvConfig, out: np.ndarray,
            rows: Sequence[int], device="cpu", verifier: SceneVerifier | None = None) -> None:
    """Write the observed points (P, 4) float32 of ``problems[k]`` into ``out[rows[k]]``, all randomness from
    ``rng`` (written in place: no second copy of a large batch's buffer).

    Full view: one batched torch draw (:func:`observation_points_batch`, a generator seeded from ``rng``) per
    OBS_CHUNK scenes; partial view: the problem's MπNets depth camera per problem (``verifier`` renders)."""
    device = torch.device(device)
    rows = np.asarray(rows)
    if cfg.observation == "partial":
        from raft_gym.sim.camera import CameraConfig

        for row, p in zip(rows, problems):
            out[row] = observation_points(p.obstacles, p.q_start, p.goal_pose, num_robot=NUM_ROBOT_POINTS,
                                          num_obstacle=NUM_OBSTACLE_POINTS, num_target=NUM_TARGET_POINTS,
                                          target_points=cfg.target_points, rng=rng, sampler=_sampler(str(device)),
                                          partial_view=CameraConfig.mpinets(p.scene_type), noise=cfg.noise,
                                          verifier=verifier.get(p))
        return
    gen = torch.Generator(device=device).manual_seed(int(rng.integers(2**63 - 1)))
    for s in range(0, len(problems), OBS_CHUNK):
        chunk = problems[s:s + OBS_CHUNK]
        prims = Primitives.stack([p.primitives() for p in chunk]).to(device)
        q = torch.as_tensor(np.stack([p.q_start for p in chunk]), dtype=torch.float32, device=device)
        goal = torch.as_tensor(np.stack([p.goal_pose for p in chunk]), dtype=torch.float32, device=device)
        pts = observation_points_batch(prims, q, goal, num_robot=NUM_ROBOT_POINTS, num_obstacle=NUM_OBSTACLE_POINTS,
                                       num_target=NUM_TARGET_POINTS, target_points=cfg.target_points,
                                       generator=gen, sampler=_sampler(str(device)))
        out[rows[s:s + len(chunk)]] = pts.cpu().numpy()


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
    except ``start_pin_error``, each a (B,) numpy array."""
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


# ---------------------------------------------------------------------------------------------- rendering
def render_image(verifier: SceneVerifier, problem: PlanningProblem, trajectory: np.ndarray | None) -> np.ndarray:
    """(H, W, 3) uint8: the problem's scene from :func:`~raft_gym.sim.render.default_camera`, the goal pose as
    axes, and the overlay of ``trajectory`` (T, 7) (or the arm at q_start when None)."""
    from raft_gym.sim.render import default_camera, render_rgb, render_trajectory

    camera, v = default_camera(problem.scene_type), verifier.get(problem)
    if trajectory is None:
        return render_rgb(v, problem.q_start, camera, target_pose=problem.goal_pose)
    return render_trajectory(v, trajectory, camera, mode="overlay", target_pose=problem.goal_pose)


# ---------------------------------------------------------------------------------------------- TorchRL
def torchrl_info_reader(batch_shape: tuple[int, ...] = ()):
    """A TorchRL ``default_info_dict_reader`` for the step info keys with explicit specs (bool / float32 of
    shape ``batch_shape``: () for the single env, (num_envs,) for the vector env), so the wrapper needs no dummy
    rollout to infer them: ``GymWrapper(env).set_info_dict_reader(torchrl_info_reader((n,)))``."""
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import default_info_dict_reader

    shape = torch.Size(batch_shape)
    spec = Composite({k: Unbounded(shape, dtype=torch.bool if d is np.bool_ else torch.float32)
                      for k, d in INFO_DTYPES.items()}, shape=shape)
    return default_info_dict_reader(list(INFO_DTYPES), spec=spec)
