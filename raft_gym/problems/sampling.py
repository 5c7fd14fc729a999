"""Planning problems of the MπNets benchmark: the ``PlanningProblem`` type, its sampler and JSON files.

A problem is a scene (obstacles in upstream order, zero-volume merged-cubby boards kept), a start
configuration ``q_start`` and a goal pose ``goal_pose`` of ``right_gripper`` (benchmark spec §2.1), with the
region rule of the evaluator: ``target_volume`` and ``negative_volumes`` (spec §4.2, §6.3).

Sampling (spec §2.2–§2.4), deterministic in the seed. ``sample_problem(scene_type, problem_type, seed)``
draws the scene ``generate_scene(scene_type, seed)`` and, from ``default_rng([scene_seed, family, 1])``
(family = index in SCENE_TYPES), the scene's "demo" pair of task-oriented candidates (pose +
collision-free IK):

* tabletop: two candidates on the task tables — 100 points uniform on the task-table tops (table ∝ area);
  over an object (SDF ≤ 0.01) the point moves to the object's top; z += 0.01 + 0.11·(1 − √U);
  R = Rz(yaw)·Ry(pitch)·Rx(roll), roll U[3π/4, 5π/4], pitch U[−π/8, π/8], yaw U[−π/2, π/2];
* cubby: pockets in the scene's ``pocket_order``; the start is the first pocket that yields a candidate,
  the target a later one; 100 positions uniform in the pocket, approach axis z = (cos θ, sin θ, 0),
  θ U[−π/4, π/4], x = (0, 0, −1), y = z × x;
* merged cubby: the scene's start / target pockets (same poses), checked against the *unmerged* cubby
  (the zero-thickness boards restored), as upstream; both share the merged volume;
* dresser: the scene's start / target drawers; 100 positions uniform in the drawer volume, z = (0, 0, −1),
  x = (cos θ, sin θ, 0), θ U[−π/4, π/4].

A pose is accepted with the first collision-free IK solution (:func:`raft_gym.robot.solve_ik`, real joint
limits; 4 q7 samples per pose, 32 more for a pose still unsolved: on 420 screened cubby, dresser and
tabletop poses these 36 samples solved 137 of the 140 poses that 512 samples solve). Collision-free means
valid under MπNets' generator rule (:meth:`raft_gym.sim.BulletVerifier.generator_valid`: no low-detail
bullet contact, no sphere self collision, and valid under the evaluator's rule — so every stored start and
goal is valid under the rule it is judged by). The floating-gripper test of the spec is exact with respect to
that check: the arm's hand and fingers at an IK solution are the gripper at the pose, so a pose whose gripper
touches an obstacle has no accepted solution. The verifier is IK's ``collision_fn`` itself. Poses are first
screened by the 275 hand + finger surface points of :class:`raft_gym.robot.RobotPointSampler` (every one lies
inside pybullet's hand / finger hulls): a pose with a point inside an obstacle is dropped before IK, which
only saves time.

Neutral configurations (spec §2.3): NEUTRAL + U[0, 0.25]^7 (one-sided), the first of 50 draws (from
``default_rng([scene_seed, family, 2])``) that is valid by the same generator rule in the final scene; no
free draw rejects the scene (tested before the demo pair: it is cheap). ``neutral_start`` goes
from it to a task candidate, ``neutral_goal`` from a task candidate to its FK pose; the task candidate is
the demo start or target with probability 1/2 each (the upstream training mix; its test sets use the start
one). The three problem types of one (scene type, seed) share the scene, the demo pair and the neutral draw
whenever they accept the same scene.

Region rule (spec §4.2): cubby / dresser task targets get their pocket / drawer volume (merged cubby: the
merged volume) and the other pockets (the 3 unmerged ones) / the other chosen drawer as negatives; tabletop
and neutral targets a 5 cm cube centred on the target with its orientation; neutral targets have all 4
pockets (merged cubby: the 4 unmerged pockets, the same union as upstream's merged volumes) / both drawers
as negatives; tabletop none.

A scene with no valid candidate is redrawn (scene seed from ``default_rng([seed, family])``), at most
``max_tries`` scenes; then RuntimeError.
"""
from __future__ import annotations

import gzip
import json
import math
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from raft_gym.geometry.sdf import cuboid_sdf, cylinder_sdf, scene_sdf
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, RobotPointSampler, fk, solve_ik
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives
from raft_gym.scene.scenes import SCENE_TYPES, Scene, generate_scene, primitive_from_dict, primitive_to_dict
from raft_gym.sim import BulletVerifier

__all__ = ["PROBLEM_TYPES", "FORMAT_NAME", "FORMAT_VERSION", "PlanningProblem", "sample_problem",
           "sample_problems", "save_problems", "load_problems", "matrix_to_quat"]

PROBLEM_TYPES = ("task_oriented", "neutral_start", "neutral_goal")
FORMAT_NAME = "raft_gym.problems"
FORMAT_VERSION = 1
POSES_PER_CANDIDATE = 100  # spec §2.2
IK_CHUNK = 8  # poses per batched IK call (the first pose in order with a solution wins)
IK_Q7_SAMPLES, IK_RETRY_Q7_SAMPLES = 4, 32  # q7 draws per pose: first pass, then for poses still unsolved
NEUTRAL_TRIES = 50  # spec §2.3: 50·n draws for n = 1
NEUTRAL_RANGE = 0.25
TARGET_CUBE = 0.05
MAX_SCENES = 100  # scenes tried per problem (dresser neutral problems succeed in ≈ 1 scene of 10)
ON_OBJECT_SDF = 0.01
TABLETOP_HEIGHT = (0.01, 0.12)


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → unit quaternion (w, x, y, z) with w ≥ 0."""
    x, y, z, w = Rotation.from_matrix(np.asarray(rot, dtype=np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


def _rotation(quat: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a quaternion (w, x, y, z)."""
    return Rotation.from_quat(np.roll(np.asarray(quat, dtype=np.float64), -1)).as_matrix()


def _check_q(q, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (7,) or not np.isfinite(q).all():
        raise ValueError(f"{name} must be a finite (7,) configuration, got shape {q.shape}")
    return q


def _check_pose(pose) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"goal_pose must be a finite (4, 4) matrix, got shape {pose.shape}")
    rot = pose[:3, :3]
    if (not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) <= 0
            or not np.array_equal(pose[3], [0.0, 0.0, 0.0, 1.0])):
        raise ValueError("goal_pose is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return pose


@dataclass(eq=False)
class PlanningProblem:
    """One planning problem; equality compares the serialised form exactly.

    ``scene_type`` in SCENE_TYPES, ``problem_type`` in PROBLEM_TYPES, ``seed`` the requested seed;
    ``obstacles`` Cuboid / Cylinder list; ``q_start`` (7,) float64; ``goal_pose`` (4, 4) float64 pose of
    right_gripper; ``target_volume`` and ``negative_volumes`` Cuboid / Cylinder; ``q_goal`` (7,) the sampler's
    goal configuration (reaches ``goal_pose`` within IK tolerance) or None; ``scene`` the generating Scene
    (support volumes, family metadata; its obstacles are ``obstacles``) or None; ``info`` plain JSON values
    (scene_seed, rejected_scenes, start_volume / target_volume indices, task_candidate).
    """

    scene_type: str
    problem_type: str
    seed: int
    obstacles: list
    q_start: np.ndarray
    goal_pose: np.ndarray
    target_volume: Cuboid | Cylinder
    negative_volumes: list = field(default_factory=list)
    q_goal: np.ndarray | None = None
    scene: Scene | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.scene_type not in SCENE_TYPES:
            raise ValueError(f"scene_type must be one of {SCENE_TYPES}, got {self.scene_type!r}")
        if self.problem_type not in PROBLEM_TYPES:
            raise ValueError(f"problem_type must be one of {PROBLEM_TYPES}, got {self.problem_type!r}")
        if isinstance(self.seed, (bool, np.bool_)) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        self.seed = int(self.seed)
        for name, items in (("obstacles", self.obstacles), ("negative_volumes", self.negative_volumes),
                            ("target_volume", [self.target_volume])):
            bad = sorted({type(o).__name__ for o in items if not isinstance(o, (Cuboid, Cylinder))})
            if bad:
                raise ValueError(f"PlanningProblem.{name} must hold Cuboid / Cylinder, got {bad}")
        self.obstacles, self.negative_volumes = list(self.obstacles), list(self.negative_volumes)
        self.q_start = _check_q(self.q_start, "q_start")
        self.goal_pose = _check_pose(self.goal_pose)
        if self.q_goal is not None:
            self.q_goal = _check_q(self.q_goal, "q_goal")
        if self.scene is not None and not isinstance(self.scene, Scene):
            raise ValueError(f"scene must be a Scene or None, got {type(self.scene).__name__}")
        try:
            self.info = json.loads(json.dumps(self.info, allow_nan=False))
        except (TypeError, ValueError) as e:
            raise ValueError(f"info must hold plain JSON values: {e}") from None

    @property
    def goal_pose7(self) -> np.ndarray:
        """(7,) goal position xyz + unit quaternion (w, x, y, z), w ≥ 0 (the env's ``goal_pose`` layout)."""
        return np.concatenate([self.goal_pose[:3, 3], matrix_to_quat(self.goal_pose[:3, :3])])

    def primitives(self, dtype: torch.dtype = torch.float32, device="cpu") -> Primitives:
        """The obstacles as single-scene padded tensors (zero-volume boards masked out)."""
        return Primitives.from_scene(self.obstacles, dtype=dtype, device=device)

    def to_dict(self) -> dict:
        """Plain JSON-safe dict; ``from_dict`` inverts it exactly."""
        scene = None
        if self.scene is not None:
            scene = {k: v for k, v in self.scene.to_dict().items() if k != "obstacles"}
        return {"scene_type": self.scene_type, "problem_type": self.problem_type, "seed": self.seed,
                "obstacles": [primitive_to_dict(o) for o in self.obstacles],
                "q_start": self.q_start.tolist(), "goal_pose": self.goal_pose.tolist(),
                "target_volume": primitive_to_dict(self.target_volume),
                "negative_volumes": [primitive_to_dict(v) for v in self.negative_volumes],
                "q_goal": None if self.q_goal is None else self.q_goal.tolist(),
                "scene": scene, "info": self.info}

    @classmethod
    def from_dict(cls, d: dict) -> "PlanningProblem":
        if not isinstance(d, dict):
            raise ValueError(f"a problem must be a dict, got {type(d).__name__}")
        required = {"scene_type", "problem_type", "seed", "obstacles", "q_start", "goal_pose", "target_volume"}
        missing = required - set(d)
        if missing:
            raise ValueError(f"problem dict is missing {sorted(missing)}")
        obstacles = [primitive_from_dict(o) for o in d["obstacles"]]
        scene = d.get("scene")
        if scene is not None:
            scene = Scene.from_dict({**scene, "obstacles": d["obstacles"]})
        return cls(scene_type=d["scene_type"], problem_type=d["problem_type"], seed=d["seed"],
                   obstacles=obstacles, q_start=d["q_start"], goal_pose=d["goal_pose"],
                   target_volume=primitive_from_dict(d["target_volume"]),
                   negative_volumes=[primitive_from_dict(v) for v in d.get("negative_volumes", [])],
                   q_goal=d.get("q_goal"), scene=scene, info=d.get("info", {}))

    def __eq__(self, other) -> bool:
        return isinstance(other, PlanningProblem) and self.to_dict() == other.to_dict()


# ---------------------------------------------------------------------------------------------- files
def save_problems(path: str | os.PathLike, problems: Sequence[PlanningProblem]) -> None:
    """Write problems as JSON ({format, version, problems}); gzip-compressed when the name ends in ``.gz``."""
    bad = [i for i, p in enumerate(problems) if not isinstance(p, PlanningProblem)]
    if bad:
        raise ValueError(f"save_problems needs PlanningProblem items; items {bad[:5]} are not")
    text = json.dumps({"format": FORMAT_NAME, "version": FORMAT_VERSION,
                       "problems": [p.to_dict() for p in problems]}, allow_nan=False)
    path = Path(path)
    if path.name.endswith(".gz"):
        with gzip.open(path, "wt", encoding="utf-8") as f:
            f.write(text)
    else:
        path.write_text(text, encoding="utf-8")


def load_problems(path: str | os.PathLike) -> list[PlanningProblem]:
    """Read a file written by :func:`save_problems`; ValueError naming the file and the problem otherwise."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
        data = json.loads(raw.decode("utf-8"))
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable problems file ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        raise ValueError(f"{path}: not a {FORMAT_NAME} file (missing or wrong 'format' key)")
    if data.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {data.get('version')!r}, this reader supports {FORMAT_VERSION}")
    if not isinstance(data.get("problems"), list):
        raise ValueError(f"{path}: 'problems' must be a list")
    out = []
    for i, d in enumerate(data["problems"]):
        try:
            out.append(PlanningProblem.from_dict(d))
        except (ValueError, TypeError, KeyError) as e:
            raise ValueError(f"{path}: problem {i}: {e}") from None
    return out


# ---------------------------------------------------------------------------------------------- pose draws
def _frames(x: np.ndarray, z: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses with rotation columns x, y = z × x, z."""
    poses = np.tile(np.eye(4), (len(origin), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3] = x, np.cross(z, x), z, origin
    return poses


def _in_cuboid(rng: np.random.Generator, box: Cuboid, n: int) -> np.ndarray:
    """(n, 3) points uniform in an oriented box."""
    local = (rng.random((n, 3)) - 0.5) * box.dims
    return local @ _rotation(box.quat).T + box.center


def _pocket_poses(rng: np.random.Generator, pocket: Cuboid, n: int = POSES_PER_CANDIDATE) -> np.ndarray:
    """Cubby poses: uniform in the pocket, approach z = (cos θ, sin θ, 0), x = −z_world (spec §2.2)."""
    p = _in_cuboid(rng, pocket, n)
    theta = rng.uniform(-math.pi / 4, math.pi / 4, n)
    z = np.stack([np.cos(theta), np.sin(theta), np.zeros(n)], -1)
    return _frames(np.tile([0.0, 0.0, -1.0], (n, 1)), z, p)


def _drawer_poses(rng: np.random.Generator, volume: Cuboid, n: int = POSES_PER_CANDIDATE) -> np.ndarray:
    """Dresser poses: uniform in the drawer volume, top-down z = (0, 0, −1), x = (cos θ, sin θ, 0)."""
    p = _in_cuboid(rng, volume, n)
    theta = rng.uniform(-math.pi / 4, math.pi / 4, n)
    x = np.stack([np.cos(theta), np.sin(theta), np.zeros(n)], -1)
    return _frames(x, np.tile([0.0, 0.0, -1.0], (n, 1)), p)


def _rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) Rz(yaw) · Ry(pitch) · Rx(roll)."""
    return Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], -1)).as_matrix()


def _object_tops(objects: list, points: np.ndarray) -> np.ndarray:
    """Per point, the top z of the last object within ON_OBJECT_SDF of it (upstream loop order), else NaN."""
    pts = torch.as_tensor(points)
    tops = np.full(len(points), np.nan)
    for o in objects:
        c = torch.as_tensor(o.center)[None]
        q = torch.as_tensor(o.quat)[None]
        if isinstance(o, Cuboid):
            sdf, top = cuboid_sdf(pts, c, torch.as_tensor(o.dims)[None], q)[:, 0], o.center[2] + o.dims[2] / 2
        else:
            sdf = cylinder_sdf(pts, c, torch.tensor([o.radius]), torch.tensor([o.height]), q)[:, 0]
            top = o.center[2] + o.height / 2
        tops[(sdf <= ON_OBJECT_SDF).numpy()] = top
    return tops


def _tabletop_poses(rng: np.random.Generator, scene: Scene, n: int = POSES_PER_CANDIDATE) -> np.ndarray:
    """Tabletop poses (spec §2.2): on the task tables or on top of an object, near top-down."""
    tables = [scene.obstacles[i] for i in scene.metadata["task_tables"]]
    areas = np.array([t.dims[0] * t.dims[1] for t in tables])
    choice = rng.choice(len(tables), size=n, p=areas / areas.sum())
    lo = np.array([t.center - t.dims / 2 for t in tables])[choice]
    hi = np.array([t.center + t.dims / 2 for t in tables])[choice]
    p = rng.uniform(lo, hi)
    p[:, 2] = hi[:, 2]
    tops = _object_tops([scene.obstacles[i] for i in scene.metadata["objects"]], p)
    p[:, 2] = np.where(np.isnan(tops), p[:, 2], tops)
    low, high = TABLETOP_HEIGHT
    p[:, 2] += low + (high - low) * (1 - np.sqrt(rng.random(n)))
    rot = _rpy(rng.uniform(3 * math.pi / 4, 5 * math.pi / 4, n), rng.uniform(-math.pi / 8, math.pi / 8, n),
               rng.uniform(-math.pi / 2, math.pi / 2, n))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rot, p
    return poses


# ---------------------------------------------------------------------------------------------- collision
@lru_cache(maxsize=1)
def _gripper_points() -> RobotPointSampler:
    return RobotPointSampler()


_VERIFIER: dict[int, BulletVerifier] = {}


def _verifier() -> BulletVerifier:
    """One pybullet verifier per process (reused across problems; a forked child makes its own)."""
    pid = os.getpid()
    if pid not in _VERIFIER:
        _VERIFIER.clear()
        _VERIFIER[pid] = BulletVerifier()
    return _VERIFIER[pid]


class _Checker:
    """Collision tests of one obstacle set: the gripper-point screen and the generator rule."""

    def __init__(self, obstacles: list):
        self.verifier = _verifier()
        self.verifier.set_scene(obstacles)
        self.prims = Primitives.from_scene(obstacles, dtype=torch.float64)

    def gripper_clear(self, poses: np.ndarray) -> np.ndarray:
        """(N,) False where a hand / finger surface point of the gripper at the pose is inside an obstacle."""
        points = _gripper_points().gripper_points(torch.as_tensor(poses), num_points=None)
        return (scene_sdf(points, self.prims) >= 0).all(-1).numpy()

    def in_collision(self, q: torch.Tensor) -> torch.Tensor:
        """(N,) True where q violates MπNets' generator rule, for IK's ``collision_fn``."""
        return torch.as_tensor(~self.verifier.generator_valid(q.detach().cpu().double().numpy()))

    def free(self, q: np.ndarray) -> bool:
        return not bool(self.in_collision(torch.as_tensor(q)[None])[0])


def _clear_batches(checker: _Checker, poses: np.ndarray):
    """Indices of the gripper-clear poses, in order, in batches of IK_CHUNK (screened lazily)."""
    pending: list[int] = []
    for start in range(0, len(poses), IK_CHUNK):
        pending += (start + np.flatnonzero(checker.gripper_clear(poses[start:start + IK_CHUNK]))).tolist()
        while len(pending) >= IK_CHUNK:
            yield pending[:IK_CHUNK]
            pending = pending[IK_CHUNK:]
    if pending:
        yield pending


def _first_candidate(checker: _Checker, poses: np.ndarray, generator: torch.Generator):
    """(pose, q) of the first pose, in order, that passes the gripper screen and has a collision-free IK
    solution (the first in q7-sample order); None if no pose does."""
    for chunk in _clear_batches(checker, poses):
        res = solve_ik(torch.as_tensor(poses[chunk]), num_solutions=1, collision_fn=checker.in_collision,
                       num_q7_samples=IK_Q7_SAMPLES, retry_q7_samples=IK_RETRY_Q7_SAMPLES, seed=generator)
        ok = np.flatnonzero(res.valid[:, 0].numpy())
        if len(ok):
            return poses[chunk[ok[0]]], res.q[ok[0], 0].double().numpy()
    return None


@dataclass
class _Candidate:
    pose: np.ndarray
    q: np.ndarray
    volume: Cuboid  # target volume when this candidate is the goal
    negatives: list
    volume_index: int | None


def _cube(pose: np.ndarray) -> Cuboid:
    return Cuboid(pose[:3, 3], [TARGET_CUBE] * 3, matrix_to_quat(pose[:3, :3]))


def _unmerged(scene: Scene) -> list:
    """Merged-cubby obstacles with the zero-thickness boards given back the cubby's board thickness."""
    names, t = scene.metadata["board_names"], scene.metadata["thickness"]
    out = list(scene.obstacles)
    for name in scene.metadata["merged_boards"]:
        board = out[names.index(name)]
        out[names.index(name)] = Cuboid(board.center, np.where(board.dims == 0, t, board.dims), board.quat)
    return out


def _pocket_candidate(checker, rng, gen, scene, pocket: int, volume: Cuboid | None = None):
    found = _first_candidate(checker, _pocket_poses(rng, scene.support_volumes[pocket]), gen)
    if found is None:
        return None
    others = [v for i, v in enumerate(scene.support_volumes) if i != pocket]
    return _Candidate(found[0], found[1], volume or scene.support_volumes[pocket], others, pocket)


def _demo_pair(scene: Scene, rng: np.random.Generator, gen: torch.Generator):
    """(start, target) task candidates of the scene (module docstring), or None."""
    kind, meta = scene.scene_type, scene.metadata
    if kind == "tabletop":
        checker = _Checker(scene.obstacles)
        pair = []
        for _ in range(2):
            found = _first_candidate(checker, _tabletop_poses(rng, scene), gen)
            if found is None:
                return None
            pair.append(_Candidate(found[0], found[1], _cube(found[0]), [], None))
        return tuple(pair)
    if kind == "cubby":
        checker = _Checker(scene.obstacles)
        order = meta["pocket_order"]
        for i, a in enumerate(order):
            start = _pocket_candidate(checker, rng, gen, scene, a)
            if start is None:
                continue
            for b in order[i + 1:]:
                target = _pocket_candidate(checker, rng, gen, scene, b)
                if target is not None:
                    return start, target
        return None
    if kind == "merged_cubby":
        checker = _Checker(_unmerged(scene))
        merged = meta["merged_volumes"][meta["merged_volume_index"]]
        pair = []
        for pocket in (meta["start_pocket"], meta["target_pocket"]):
            cand = _pocket_candidate(checker, rng, gen, scene, pocket, merged)
            if cand is None:
                return None
            pair.append(cand)
        return tuple(pair)
    checker = _Checker(scene.obstacles)
    chosen = [meta["drawers"][meta["start_drawer"]]["volume_index"],
              meta["drawers"][meta["target_drawer"]]["volume_index"]]
    pair = []
    for k, other in (chosen, chosen[::-1]):
        found = _first_candidate(checker, _drawer_poses(rng, scene.support_volumes[k]), gen)
        if found is None:
            return None
        pair.append(_Candidate(found[0], found[1], scene.support_volumes[k], [scene.support_volumes[other]], k))
    return tuple(pair)


def _neutral(checker: _Checker, rng: np.random.Generator) -> np.ndarray | None:
    """First collision-free NEUTRAL + U[0, 0.25]^7 of NEUTRAL_TRIES draws inside the real limits, else None."""
    draws = NEUTRAL.numpy() + rng.uniform(0.0, NEUTRAL_RANGE, (NEUTRAL_TRIES, 7))
    lim = JOINT_LIMITS.numpy()
    for q in draws:
        if ((q >= lim[:, 0]) & (q <= lim[:, 1])).all() and checker.free(q):
            return q
    return None


def _neutral_negatives(scene: Scene) -> list:
    if scene.scene_type in ("cubby", "merged_cubby"):
        return list(scene.support_volumes)
    if scene.scene_type == "dresser":
        meta = scene.metadata
        return [scene.support_volumes[meta["drawers"][meta[k]]["volume_index"]]
                for k in ("start_drawer", "target_drawer")]
    return []


def _problem_in_scene(scene: Scene, problem_type: str, family: int) -> dict | None:
    """PlanningProblem fields for one scene, or None if sampling failed.

    The demo pair draws from ``default_rng([scene.seed, family, 1])``, the neutral configuration and the
    choice of task candidate from ``default_rng([scene.seed, family, 2])``, so the three problem types of a
    scene share them. Neutral types test the (cheap) neutral draw first.
    """
    pair_rng = np.random.default_rng([scene.seed, family, 1])
    neutral_rng = np.random.default_rng([scene.seed, family, 2])
    q_neutral = None
    if problem_type != "task_oriented":
        q_neutral = _neutral(_Checker(scene.obstacles), neutral_rng)
        if q_neutral is None:
            return None
    pair = _demo_pair(scene, pair_rng, torch.Generator().manual_seed(int(pair_rng.integers(2**62))))
    if pair is None:
        return None
    start, target = pair
    common = {"obstacles": list(scene.obstacles), "scene": scene}
    if problem_type == "task_oriented":
        return {**common, "q_start": start.q, "goal_pose": target.pose, "q_goal": target.q,
                "target_volume": target.volume, "negative_volumes": target.negatives,
                "info": {"start_volume": start.volume_index, "target_volume": target.volume_index}}
    which = "start" if neutral_rng.random() < 0.5 else "target"
    task = start if which == "start" else target
    info = {"task_candidate": which, "task_volume": task.volume_index}
    if problem_type == "neutral_start":
        return {**common, "q_start": q_neutral, "goal_pose": task.pose, "q_goal": task.q,
                "target_volume": task.volume, "negative_volumes": task.negatives, "info": info}
    goal = fk(torch.as_tensor(q_neutral)).numpy()
    return {**common, "q_start": task.q, "goal_pose": goal, "q_goal": q_neutral, "target_volume": _cube(goal),
            "negative_volumes": _neutral_negatives(scene), "info": info}


def sample_problem(scene_type: str, problem_type: str, seed: int, max_tries: int = MAX_SCENES) -> PlanningProblem:
    """One problem, deterministic in (scene_type, problem_type, seed); see the module docstring.

    The first scene is ``generate_scene(scene_type, seed)``; a scene without a valid problem is replaced by
    one with a seed drawn from ``default_rng([seed, family])``, up to ``max_tries`` scenes (RuntimeError).
    """
    if scene_type not in SCENE_TYPES:
        raise ValueError(f"scene_type must be one of {SCENE_TYPES}, got {scene_type!r}")
    if problem_type not in PROBLEM_TYPES:
        raise ValueError(f"problem_type must be one of {PROBLEM_TYPES}, got {problem_type!r}")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(max_tries, bool) or not isinstance(max_tries, int) or max_tries < 1:
        raise ValueError(f"max_tries must be a positive int, got {max_tries!r}")
    family = SCENE_TYPES.index(scene_type)
    reseed = np.random.default_rng([int(seed), family])
    scene_seed = int(seed)
    for attempt in range(max_tries):
        scene = generate_scene(scene_type, scene_seed)
        found = _problem_in_scene(scene, problem_type, family)
        if found is not None:
            found["info"] = {"scene_seed": scene_seed, "rejected_scenes": attempt, **found["info"]}
            return PlanningProblem(scene_type=scene_type, problem_type=problem_type, seed=int(seed), **found)
        scene_seed = int(reseed.integers(2**62))
    raise RuntimeError(f"no valid {scene_type} / {problem_type} problem for seed {seed} in {max_tries} scenes "
                       f"(each scene: {POSES_PER_CANDIDATE} poses per candidate, IK valid under MπNets' generator rule)")


def sample_problems(n: int, scene_type: str = "mixed", problem_type: str = "mixed", seed: int = 0,
                    max_tries: int = MAX_SCENES) -> list[PlanningProblem]:
    """``n`` problems; "mixed" draws the scene type / problem type uniformly per problem, and every problem
    gets a derived seed, all from ``default_rng(seed)``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative int, got {n!r}")
    for name, value, allowed in (("scene_type", scene_type, SCENE_TYPES),
                                 ("problem_type", problem_type, PROBLEM_TYPES)):
        if value != "mixed" and value not in allowed:
            raise ValueError(f"{name} must be 'mixed' or one of {allowed}, got {value!r}")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    out = []
    for _ in range(int(n)):
        st = SCENE_TYPES[rng.integers(len(SCENE_TYPES))] if scene_type == "mixed" else scene_type
        pt = PROBLEM_TYPES[rng.integers(len(PROBLEM_TYPES))] if problem_type == "mixed" else problem_type
        out.append(sample_problem(st, pt, int(rng.integers(2**62)), max_tries))
    return out
