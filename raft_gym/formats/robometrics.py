"""robometrics / cuRobo problem YAML, read and written (the sets cuRobo and VAMP report on, MπNets' among them).

The layout, as robometrics' own loader (``robometrics/datasets.py``: ``structure_problems``) and cuRobo's
``benchmark/robometrics_benchmark.py`` read it::

    <set name>:                      # e.g. cubby_neutral_start: "<scene type>_<problem type>" for MπNets' sets
      - start: [7 joints]            # rad
        goal_pose: {position_xyz: [x, y, z], quaternion_wxyz: [w, x, y, z]}
        goal_ik: [[7 joints], ...]   # IK solutions of goal_pose (may be empty)
        collision_buffer_ik: 0.0     # cuRobo skips a problem whose value is < 0
        obstacles:
          cuboid:   {<name>: {dims: [dx, dy, dz], pose: [x, y, z, qw, qx, qy, qz]}}
          cylinder: {<name>: {radius: r, height: h, pose: [x, y, z, qw, qx, qy, qz]}}
        world_frame: ...             # required by robometrics' newest strict loader; its value is never read

Quaternions are (w, x, y, z) everywhere (geometrout / pyquaternion and cuRobo's ``Pose.from_list`` order); an
older robometrics loader reads ``goal_pose`` as one list [x, y, z, qw, qx, qy, qz], also accepted here.

**Goal frame.** robometrics' code does not name the frame of ``goal_pose``: its evaluator compares the pose
with whatever end-effector trajectory the caller passes, and cuRobo's benchmark plans its ``ee_link``,
``panda_hand``, to it. MπNets (and raft-gym) score ``right_gripper`` = panda_hand · Trans(0, 0, 0.1) · Rz(π)
(benchmark spec §2.1). ``goal_frame="auto"`` (the reader's default) decides per problem from ``goal_ik``: the
frame whose FK of the first IK solution is the goal pose (≤ 1 mm, ≤ 0.5°); a problem with no IK solution, or
one that matches neither frame, needs ``goal_frame`` named. The writer writes ``panda_hand`` poses by default
(what cuRobo's benchmark plans to); ``goal_frame="right_gripper"`` writes MπNets' frame.

What robometrics does not carry: the evaluator's region rule (``target_volume``, ``negative_volumes``) and our
seeds. A problem read without them gets MπNets' default region, a 5 cm cube centred on the target with its
orientation, and no negative volumes (exact for tabletop and neutral targets; cubby / dresser task targets
lose their pocket / drawer test), its index in the set as seed, and ``info.source = "robometrics"``.
``write_robometrics(..., extras=True)`` adds a ``raft_gym`` entry per problem with those fields, so that
our split → YAML → our split gives the same problems; robometrics' strict loader rejects that extra key, so
the default writes the plain format.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import yaml

from raft_gym.files import write_atomic
from raft_gym.problems import PROBLEM_TYPES, TARGET_CUBE, PlanningProblem, matrix_to_quat
from raft_gym.robot import fk
from raft_gym.scene.primitives import Cuboid, Cylinder, quat_to_rotation
from raft_gym.scene.scenes import SCENE_TYPES, primitive_to_dict
from raft_gym.validate import check_choice

__all__ = ["read_robometrics", "robometrics_problems", "write_robometrics", "GOAL_FRAMES", "HAND_TO_RIGHT_GRIPPER",
           "looks_like_robometrics"]

GOAL_FRAMES = ("auto", "right_gripper", "panda_hand")
#: right_gripper = panda_hand · HAND_TO_RIGHT_GRIPPER (benchmark spec §2.1: Trans(0, 0, 0.1) · Rz(π))
HAND_TO_RIGHT_GRIPPER = np.array([[-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.1],
                                  [0.0, 0.0, 0.0, 1.0]])
FRAME_MATCH = (1e-3, 0.5)  # m, deg: an IK solution's FK "is" the goal pose
UNIT_TOLERANCE = 1e-3  # |‖q‖ − 1| allowed for a file's quaternion
WORLD_FRAME = "panda_link0"  # the robot's base frame, which every pose is expressed in
EXTRAS_KEY = "raft_gym"
REQUIRED = ("start", "goal_pose", "obstacles")


class _Bad(ValueError):
    """A field of one problem is malformed (carries the field's path)."""


def _vector(value, n: int, field: str) -> np.ndarray:
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _Bad(f"{field} must be a list of {n} numbers, got {value!r}") from None
    if out.shape != (n,) or not np.isfinite(out).all():
        raise _Bad(f"{field} must be a list of {n} finite numbers, got {value!r}")
    return out


def _unit_quat(value, field: str) -> np.ndarray:
    q = _vector(value, 4, field)
    if abs(np.linalg.norm(q) - 1.0) > UNIT_TOLERANCE:
        raise _Bad(f"{field} is not a unit quaternion (norm {np.linalg.norm(q):.6f})")
    return q  # the primitives and quat_to_rotation normalise it


def _pose_matrix(position: np.ndarray, quat: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = quat_to_rotation(quat), position
    return pose


def _goal_pose(value) -> np.ndarray:
    if isinstance(value, dict):
        missing = [k for k in ("position_xyz", "quaternion_wxyz") if k not in value]
        if missing:
            raise _Bad(f"goal_pose is missing {missing}")
        return _pose_matrix(_vector(value["position_xyz"], 3, "goal_pose.position_xyz"),
                            _unit_quat(value["quaternion_wxyz"], "goal_pose.quaternion_wxyz"))
    seven = _vector(value, 7, "goal_pose")
    return _pose_matrix(seven[:3], _unit_quat(seven[3:], "goal_pose[3:]"))


def _obstacles(value) -> list:
    if not isinstance(value, dict) or set(value) - {"cuboid", "cylinder"}:
        raise _Bad(f"obstacles must be a mapping with keys cuboid / cylinder, got {value!r:.80}")
    named = []
    for kind, keys in (("cuboid", ("dims", "pose")), ("cylinder", ("radius", "height", "pose"))):
        group = value.get(kind) or {}
        if not isinstance(group, dict):
            raise _Bad(f"obstacles.{kind} must map names to obstacles, got {type(group).__name__}")
        for name, spec in group.items():
            field = f"obstacles.{kind}.{name}"
            if not isinstance(spec, dict) or any(k not in spec for k in keys):
                raise _Bad(f"{field} must have {', '.join(keys)}")
            pose = _vector(spec["pose"], 7, f"{field}.pose")
            quat = _unit_quat(pose[3:], f"{field}.pose[3:]")
            if kind == "cuboid":
                dims = _vector(spec["dims"], 3, f"{field}.dims")
                if (dims < 0).any():
                    raise _Bad(f"{field}.dims must be >= 0, got {dims.tolist()}")
                named.append((str(name), Cuboid(pose[:3], dims, quat)))
            else:
                radius, height = (float(_vector([spec[k]], 1, f"{field}.{k}")[0]) for k in ("radius", "height"))
                if radius <= 0 or height <= 0:
                    raise _Bad(f"{field} needs radius > 0 and height > 0, got {radius}, {height}")
                named.append((str(name), Cylinder(pose[:3], radius, height, quat)))
    if all(n.startswith("obstacle_") and n[9:].isdigit() for n, _ in named):
        named.sort(key=lambda item: int(item[0][9:]))  # our writer's names keep the scene's obstacle order
    return [o for _, o in named]


def _set_name(name) -> tuple[str, str]:
    for problem_type in PROBLEM_TYPES:
        scene_type = str(name).removesuffix("_" + problem_type)
        if str(name).endswith("_" + problem_type) and scene_type in SCENE_TYPES:
            return scene_type, problem_type
    raise ValueError(f"problem set {name!r}: not <scene type>_<problem type> of MπNets' benchmark "
                     f"(scene types {list(SCENE_TYPES)}, problem types {list(PROBLEM_TYPES)})")


def _frame_of(goal: np.ndarray, goal_ik: list[np.ndarray]) -> str:
    if not goal_ik:
        raise _Bad("goal_pose: goal_frame='auto' needs a goal_ik solution to tell panda_hand from right_gripper; "
                   "name goal_frame")
    q = torch.as_tensor(goal_ik[0])
    for frame in ("right_gripper", "panda_hand"):
        pose = fk(q, frame).numpy()
        cos = np.clip((np.trace(pose[:3, :3].T @ goal[:3, :3]) - 1) / 2, -1, 1)
        close = np.linalg.norm(pose[:3, 3] - goal[:3, 3]) <= FRAME_MATCH[0]
        if close and math.degrees(math.acos(cos)) <= FRAME_MATCH[1]:
            return frame
    raise _Bad("goal_pose matches the FK of goal_ik[0] in neither right_gripper nor panda_hand; name goal_frame")


def _problem(raw, scene_type: str, problem_type: str, index: int, set_name: str, goal_frame: str) -> PlanningProblem:
    if not isinstance(raw, dict):
        raise _Bad(f"a problem must be a mapping, got {type(raw).__name__}")
    missing = [k for k in REQUIRED if k not in raw]
    if missing:
        raise _Bad(f"missing field(s) {missing}")
    start = _vector(raw["start"], 7, "start")
    goal = _goal_pose(raw["goal_pose"])
    ik = raw.get("goal_ik") or []
    if not isinstance(ik, list):
        raise _Bad(f"goal_ik must be a list of 7-joint solutions, got {ik!r:.80}")
    ik = [ik] if len(ik) == 7 and not isinstance(ik[0], (list, tuple)) else ik  # cuRobo writes one solution back
    goal_ik = [_vector(q, 7, f"goal_ik[{k}]") for k, q in enumerate(ik)]
    obstacles = _obstacles(raw["obstacles"])
    extras = raw.get(EXTRAS_KEY)
    if extras is not None:  # our own export: the exact right_gripper goal, region rule, seed, scene and info
        if not isinstance(extras, dict):
            raise _Bad(f"{EXTRAS_KEY} must be a mapping, got {type(extras).__name__}")
        try:
            return PlanningProblem.from_dict({**extras, "scene_type": scene_type, "problem_type": problem_type,
                                              "obstacles": [primitive_to_dict(o) for o in obstacles],
                                              "q_start": start.tolist()})
        except (KeyError, TypeError, ValueError) as e:
            raise _Bad(f"{EXTRAS_KEY}: {e}") from None
    frame = _frame_of(goal, goal_ik) if goal_frame == "auto" else goal_frame
    if frame == "panda_hand":
        goal = goal @ HAND_TO_RIGHT_GRIPPER
        goal[:3, :3] = quat_to_rotation(matrix_to_quat(goal[:3, :3]))  # re-orthonormalise after the product
    buffer = raw.get("collision_buffer_ik")
    info = {"source": "robometrics", "set": str(set_name), "index": index, "goal_frame": frame,
            "collision_buffer_ik": None if buffer is None else float(buffer)}
    target = Cuboid(goal[:3, 3], [TARGET_CUBE] * 3, matrix_to_quat(goal[:3, :3]))
    return PlanningProblem(scene_type=scene_type, problem_type=problem_type, seed=index, obstacles=obstacles,
                           q_start=start, goal_pose=goal, target_volume=target, negative_volumes=[],
                           q_goal=goal_ik[0] if goal_ik else None, info=info)


def looks_like_robometrics(data) -> bool:
    """Whether parsed YAML ``data`` has the layout of the module docstring (a mapping of lists of problems,
    each a mapping with ``start``); the other fields are checked per problem."""
    return (isinstance(data, dict) and bool(data) and all(isinstance(v, list) for v in data.values())
            and all(isinstance(p, dict) and "start" in p for v in data.values() for p in v))


def read_robometrics(path: str | os.PathLike, goal_frame: str = "auto") -> list[PlanningProblem]:
    """Every problem of a robometrics YAML file, in file order (module docstring). ValueError, one line naming
    the file, the set, the problem index and the field, on malformed input; nothing is returned half-read."""
    check_choice("goal_frame", goal_frame, GOAL_FRAMES)
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: not a readable YAML file ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if not looks_like_robometrics(data):
        raise ValueError(f"{path}: not a robometrics problem file (a mapping of set names to lists of problems "
                         "with start / goal_pose / obstacles)")
    return robometrics_problems(data, path, goal_frame)


def robometrics_problems(data: dict, path: str | os.PathLike, goal_frame: str = "auto") -> list[PlanningProblem]:
    """The problems of YAML ``data`` already parsed from ``path`` (:func:`looks_like_robometrics` holds); the
    checks and errors of :func:`read_robometrics`, which names ``path`` in them."""
    check_choice("goal_frame", goal_frame, GOAL_FRAMES)
    problems = []
    for name, items in data.items():
        try:
            scene_type, problem_type = _set_name(name)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        for i, raw in enumerate(items):
            try:
                problems.append(_problem(raw, scene_type, problem_type, i, name, goal_frame))
            except ValueError as e:
                raise ValueError(f"{path}: set {name!r}, problem {i}: {e}") from None
    return problems


def _pose7(center, quat) -> list[float]:
    return [float(v) for v in (*np.asarray(center), *np.asarray(quat))]


def _entry(p: PlanningProblem, goal_frame: str, extras: bool) -> dict:
    goal = p.goal_pose if goal_frame == "right_gripper" else p.goal_pose @ np.linalg.inv(HAND_TO_RIGHT_GRIPPER)
    obstacles: dict = {"cuboid": {}, "cylinder": {}}
    for i, o in enumerate(p.obstacles):
        if isinstance(o, Cuboid):
            obstacles["cuboid"][f"obstacle_{i:03d}"] = {"dims": [float(v) for v in o.dims],
                                                        "pose": _pose7(o.center, o.quat)}
        else:
            obstacles["cylinder"][f"obstacle_{i:03d}"] = {"radius": float(o.radius), "height": float(o.height),
                                                          "pose": _pose7(o.center, o.quat)}
    entry = {"start": [float(v) for v in p.q_start],
             "goal_pose": {"position_xyz": [float(v) for v in goal[:3, 3]],
                           "quaternion_wxyz": [float(v) for v in matrix_to_quat(goal[:3, :3])]},
             "goal_ik": [] if p.q_goal is None else [[float(v) for v in p.q_goal]],
             "collision_buffer_ik": 0.0,  # the goal configuration is valid under MπNets' rule with no buffer
             "obstacles": obstacles, "world_frame": WORLD_FRAME}
    if extras:
        entry[EXTRAS_KEY] = {k: v for k, v in p.to_dict().items()
                             if k not in ("scene_type", "problem_type", "obstacles", "q_start")}
    return entry


def write_robometrics(path: str | os.PathLike, problems: Sequence[PlanningProblem], goal_frame: str = "panda_hand",
                      extras: bool = False) -> Path:
    """Write ``problems`` as robometrics YAML (module docstring), one set per "<scene type>_<problem type>" in
    order of first appearance; ``goal_frame`` of the written ``goal_pose``; ``extras`` adds our region rule,
    seed and info per problem (exact round trip, not accepted by robometrics' strict loader). Atomic."""
    check_choice("goal_frame", goal_frame, GOAL_FRAMES[1:])
    bad = [i for i, p in enumerate(problems) if not isinstance(p, PlanningProblem)]
    if bad:
        raise ValueError(f"write_robometrics needs PlanningProblem items; items {bad[:5]} are not")
    sets: dict[str, list] = {}
    for p in problems:
        sets.setdefault(f"{p.scene_type}_{p.problem_type}", []).append(_entry(p, goal_frame, extras))
    return write_atomic(path, yaml.safe_dump(sets, sort_keys=False, default_flow_style=None, width=120))
