"""What :class:`~raft_gym.envs.planning_env.PlanningEnv` and :class:`~raft_gym.envs.vector_env.PlanningVectorEnv`
share: the validated configuration, the spaces, where problems come from and the observation. Both score with
the ONE implementation of :mod:`raft_gym.engine` (the single env is the vector computation at batch size 1).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Sequence

import numpy as np
import torch
from gymnasium import spaces

from raft_gym.engine import INFO_DTYPES, REWARD_MODES, VERIFY_MODES, SceneVerifier, resolve_split
from raft_gym.formats import read_problem_file
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, sample_problem
from raft_gym.robot import JOINT_LIMITS, RobotPointSampler
from raft_gym.scene.pointcloud import LABEL_TARGET, observation_points, observation_points_batch
from raft_gym.scene.primitives import Cuboid, Primitives
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.validate import check_choice, check_int

__all__ = ["SCENES", "PROBLEM_TYPE_CHOICES", "PROBLEM_ORDERS", "OBSERVATION_MODES", "RENDER_MODES",
           "NUM_ROBOT_POINTS", "NUM_OBSTACLE_POINTS", "NUM_TARGET_POINTS", "POINT_BOUND", "UnknownKwargError",
           "EnvConfig", "observation_space", "action_space", "check_problem", "ProblemSource", "observe",
           "torchrl_info_reader"]

SCENES = (*SCENE_TYPES, "mixed")
PROBLEM_TYPE_CHOICES = (*PROBLEM_TYPES, "mixed")
PROBLEM_ORDERS = ("sequential", "random")
OBSERVATION_MODES = ("full", "partial")
RENDER_MODES = (None, "rgb_array")
NUM_ROBOT_POINTS, NUM_OBSTACLE_POINTS, NUM_TARGET_POINTS = 2048, 4096, 128
#: m: every observed coordinate lies in [−POINT_BOUND, POINT_BOUND]: obstacles are checked to lie inside, the robot
#: reaches < 1.2 m, and the depth camera (within 3 m of the base) drops returns beyond its far plane (10 m)
POINT_BOUND = 16.0
OBS_CHUNK = 64  # scenes per batched point-cloud call (bounds its pool-key temporaries)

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
    problems: str | os.PathLike | None = None
    problem_order: str = "sequential"
    num_anchors: int = 8
    num_waypoints: int = 50
    verify: str = "bullet"
    reward: str = "clearance"
    target_points: bool = False
    observation: str = "full"
    noise: object = None
    render_mode: str | None = None

    def __post_init__(self):
        check_choice("scene", self.scene, SCENES)
        check_choice("problem_type", self.problem_type, PROBLEM_TYPE_CHOICES)
        check_choice("problem_order", self.problem_order, PROBLEM_ORDERS)
        check_choice("verify", self.verify, VERIFY_MODES)
        check_choice("reward", self.reward, REWARD_MODES)
        check_choice("observation", self.observation, OBSERVATION_MODES)
        check_choice("render_mode", self.render_mode, RENDER_MODES)
        object.__setattr__(self, "num_anchors", check_int("num_anchors", self.num_anchors, 2))
        object.__setattr__(self, "num_waypoints", check_int("num_waypoints", self.num_waypoints, 2))
        if not isinstance(self.target_points, (bool, np.bool_)):
            raise ValueError(f"target_points must be True or False, got {self.target_points!r}")
        object.__setattr__(self, "target_points", bool(self.target_points))
        if self.noise is not None:
            from raft_gym.scene.camera import NoiseModel

            if not isinstance(self.noise, NoiseModel):
                raise ValueError(f"noise must be a raft_gym.scene.camera.NoiseModel or None, got "
                                 f"{type(self.noise).__name__}")
            if self.observation != "partial":
                raise ValueError("noise applies to the depth camera: it needs observation='partial'")
        if self.split is not None and self.problems is not None:
            raise ValueError("give split (a bundled name or a file) or problems (a file), not both")
        if self.problems is not None:
            if not isinstance(self.problems, (str, os.PathLike)) or not os.path.isfile(self.problems):
                raise ValueError(f"problems must be a problems file, got {self.problems!r}")
        if self.split is not None:
            resolve_split(self.split)

    @property
    def source(self) -> str | os.PathLike | None:
        """Where the problems come from: the split name / file, the problems file, or None (sampled)."""
        return self.split if self.split is not None else self.problems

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
def check_problem(problem, where: str) -> PlanningProblem:
    """``problem`` if the env can pose it (its q_start, goal and obstacles inside the observation space);
    ValueError starting with ``where`` otherwise."""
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
        if cfg.source is not None:
            problems = read_problem_file(resolve_split(cfg.source))
            kept = [p for p in problems if cfg.scene in ("mixed", p.scene_type)
                    and cfg.problem_type in ("mixed", p.problem_type)]
            if not kept:
                raise ValueError(f"split {str(cfg.source)!r} ({len(problems)} problems) has none with "
                                 f"scene={cfg.scene!r} and problem_type={cfg.problem_type!r}")
            self.problems = [check_problem(p, f"split {str(cfg.source)!r} problem {i}") for i, p in enumerate(kept)]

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
        i = check_int("options['problem_index']", index, 0)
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
            return [(check_problem(options["problem"], "options['problem']"), -1)] * count
        if "problems" in options:
            items = list(options["problems"])
            if len(items) != count:
                raise ValueError(f"options['problems'] has {len(items)} problems for {count} envs being reset")
            return [(check_problem(p, f"options['problems'][{i}]"), -1) for i, p in enumerate(items)]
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


# ---------------------------------------------------------------------------------------------- observation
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
        from raft_gym.scene.camera import CameraConfig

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
