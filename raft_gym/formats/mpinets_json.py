"""MπNets' test-set structure as plain JSON: what the released pickles hold, without pickling anything.

The layout mirrors the pickles (benchmark spec §4.2) field for field, with geometrout objects spelled out::

    {"format": "mpinets-json", "version": 1,
     "problems": {<scene type>: {<problem type>: [
         {"target": [x, y, z, qw, qx, qy, qz],          # right_gripper pose (MπNets' frame and quaternion order)
          "q0": [7 joints],
          "target_volume": {"primitive": "cuboid", "center": [...], "dims": [...], "quat": [w, x, y, z]},
          "obstacles": [<primitive>, ...],                # cuboid / cylinder ({"radius", "height"} for a cylinder)
          "target_negative_volumes": [<primitive>, ...]}, ...]}}}

A reader of MπNets' pickles can convert them with ``json.dump`` of these dicts; MπNets' ``PlanningProblem``
is rebuilt from one entry as ``PlanningProblem(target=SE3(pos, quaternion), q0=..., target_volume=...,
obstacles=..., target_negative_volumes=...)``. Our seeds and info do not travel: a problem read back has its
index in its list as seed and ``info.source = "mpinets-json"``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from raft_gym.files import write_json_atomic
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, matrix_to_quat
from raft_gym.scene.primitives import quat_to_rotation
from raft_gym.scene.scenes import SCENE_TYPES, primitive_from_dict, primitive_to_dict

__all__ = ["FORMAT_NAME", "read_mpinets_json", "write_mpinets_json", "mpinets_json_dict"]

FORMAT_NAME = "mpinets-json"
FORMAT_VERSION = 1
UNIT_TOLERANCE = 1e-3


def _entry(p: PlanningProblem) -> dict:
    return {"target": [*map(float, p.goal_pose[:3, 3]), *map(float, matrix_to_quat(p.goal_pose[:3, :3]))],
            "q0": p.q_start.tolist(), "target_volume": primitive_to_dict(p.target_volume),
            "obstacles": [primitive_to_dict(o) for o in p.obstacles],
            "target_negative_volumes": [primitive_to_dict(v) for v in p.negative_volumes]}


def mpinets_json_dict(problems: Sequence[PlanningProblem]) -> dict:
    """The module docstring's dict for ``problems`` (scene types and problem types in first-seen order)."""
    bad = [i for i, p in enumerate(problems) if not isinstance(p, PlanningProblem)]
    if bad:
        raise ValueError(f"mpinets-json needs PlanningProblem items; items {bad[:5]} are not")
    tree: dict = {}
    for p in problems:
        tree.setdefault(p.scene_type, {}).setdefault(p.problem_type, []).append(_entry(p))
    return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "problems": tree}


def write_mpinets_json(path: str | os.PathLike, problems: Sequence[PlanningProblem]) -> Path:
    """Write :func:`mpinets_json_dict` of ``problems`` to ``path`` atomically."""
    return write_json_atomic(path, mpinets_json_dict(problems), indent=None)


def _problem(raw, scene_type: str, problem_type: str, index: int) -> PlanningProblem:
    if not isinstance(raw, dict):
        raise ValueError(f"a problem must be an object, got {type(raw).__name__}")
    missing = [k for k in ("target", "q0", "target_volume", "obstacles") if k not in raw]
    if missing:
        raise ValueError(f"missing field(s) {missing}")
    target = np.asarray(raw["target"], dtype=np.float64)
    if target.shape != (7,) or not np.isfinite(target).all():
        raise ValueError(f"target must be 7 finite numbers [x, y, z, qw, qx, qy, qz], got {raw['target']!r:.80}")
    if abs(np.linalg.norm(target[3:]) - 1) > UNIT_TOLERANCE:
        raise ValueError(f"target[3:] is not a unit quaternion (norm {np.linalg.norm(target[3:]):.6f})")
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = quat_to_rotation(target[3:]), target[:3]
    fields = {"target_volume": raw["target_volume"], "obstacles": raw["obstacles"],
              "target_negative_volumes": raw.get("target_negative_volumes", [])}
    try:
        volume = primitive_from_dict(fields["target_volume"])
        obstacles = [primitive_from_dict(o) for o in fields["obstacles"]]
        negatives = [primitive_from_dict(v) for v in fields["target_negative_volumes"]]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"a primitive is malformed ({type(e).__name__}: {e})") from None
    return PlanningProblem(scene_type=scene_type, problem_type=problem_type, seed=index, obstacles=obstacles,
                           q_start=raw["q0"], goal_pose=pose, target_volume=volume, negative_volumes=negatives,
                           info={"source": FORMAT_NAME, "index": index})


def read_mpinets_json(path: str | os.PathLike) -> list[PlanningProblem]:
    """Every problem of an mpinets-json file (scene type, then problem type, then list order); ValueError,
    one line naming the file, the (scene type, problem type, index) and the field, on malformed input."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME or not isinstance(data.get("problems"), dict):
        raise ValueError(f"{path}: not an {FORMAT_NAME} file (no 'format': '{FORMAT_NAME}' with 'problems')")
    if data.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: {FORMAT_NAME} version {data.get('version')!r} is not supported "
                         f"(only {FORMAT_VERSION})")
    problems = []
    for scene_type, by_type in data["problems"].items():
        if scene_type not in SCENE_TYPES or not isinstance(by_type, dict):
            raise ValueError(f"{path}: scene type {scene_type!r} is not one of {list(SCENE_TYPES)}")
        for problem_type, items in by_type.items():
            if problem_type not in PROBLEM_TYPES or not isinstance(items, list):
                raise ValueError(f"{path}: {scene_type}: problem type {problem_type!r} is not one of "
                                 f"{list(PROBLEM_TYPES)}")
            for i, raw in enumerate(items):
                try:
                    problems.append(_problem(raw, scene_type, problem_type, i))
                except ValueError as e:
                    raise ValueError(f"{path}: ({scene_type}, {problem_type}, {i}): {e}") from None
    return problems
