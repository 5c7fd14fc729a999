"""The planning problem of the MπNets benchmark (:class:`PlanningProblem`) and its JSON files.

A problem is a scene (obstacles in upstream order, zero-volume merged-cubby boards kept), a start
configuration ``q_start`` and a goal pose ``goal_pose`` of ``right_gripper`` (benchmark spec §2.1), with the
region rule of the evaluator: ``target_volume`` and ``negative_volumes`` (spec §4.2, §6.3).
"""
from __future__ import annotations

import gzip
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives
from raft_gym.scene.scenes import SCENE_TYPES, Scene, primitive_from_dict, primitive_to_dict
from raft_gym.validate import check_seed

__all__ = ["PROBLEM_TYPES", "FORMAT_NAME", "FORMAT_VERSION", "TARGET_CUBE", "PlanningProblem", "save_problems",
           "load_problems", "matrix_to_quat"]

PROBLEM_TYPES = ("task_oriented", "neutral_start", "neutral_goal")
FORMAT_NAME = "raft_gym.problems"
FORMAT_VERSION = 1
TARGET_CUBE = 0.05  # m: side of the target cube of tabletop and neutral goals (spec §4.2)


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → unit quaternion (w, x, y, z) with w ≥ 0."""
    x, y, z, w = Rotation.from_matrix(np.asarray(rot, dtype=np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q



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
        self.seed = check_seed(self.seed)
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

