"""No test problem in the training data: :func:`check_disjoint` compares generated shards with the benchmark
splits.

Training problem seeds and split problem seeds are disjoint by construction (:mod:`raft_gym.data.shards`);
this checks what they sample. A shard row leaks when it shares with any problem of the splits
- its problem seed and scene type (the same sampled problem),
- its scene: the obstacles (kind, centre, size, quaternion) rounded to ``ROUND`` m, in order, or
- its start / goal: q_start and the goal pose (top three rows) rounded to ``ROUND``.
Split problems of the hybrid / both definitions carry revised goals; their scenes and starts are the sampled
ones, so a training copy of the sampled problem is caught by its scene.

A row whose scene the shard rebuilds is ``generate_scene(scene_type, s)`` of its scene seed s
(:meth:`CompactShard.rebuilt_scene_seed`): where every split problem records the seed its scene was drawn from
(``info["scene_seed"]``, as ``sample_problem`` and ``CompactShard.problem`` write it), such a row's scene is
compared by (scene type, seed) without rebuilding it — a different seed draws different continuous obstacle
values — and by its obstacles otherwise (``rebuild_scenes=True``: always). Keys come from the shard's columns;
no problem is constructed.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from raft_gym.data.compact import CompactShard
from raft_gym.data.splits import available_splits, load_split
from raft_gym.formats import read_problem_file
from raft_gym.problems import PlanningProblem
from raft_gym.scene.primitives import Cuboid
from raft_gym.scene.scenes import SCENE_TYPES

__all__ = ["ROUND", "problem_keys", "row_keys", "check_disjoint"]

ROUND = 6  # decimals: µm / µrad
#: how an error names a shared key
LABELS = {"seed": "seed", "scene": "scene", "scene_seed": "scene (its seed)", "start_goal": "start/goal"}


def _digest(*arrays) -> str:
    parts = [np.round(np.asarray(a, dtype=np.float64), ROUND) + 0.0 for a in arrays]  # + 0.0: no -0.0
    return hashlib.sha256(b"".join(p.tobytes() for p in parts)).hexdigest()


def problem_keys(problem: PlanningProblem) -> dict[str, tuple]:
    """The keys a leak is detected by (module docstring): ``seed``, ``scene``, ``start_goal``, and
    ``scene_seed`` where ``problem.info`` records it."""
    obstacles = [np.r_[float(isinstance(o, Cuboid)), o.center,
                       o.dims if isinstance(o, Cuboid) else [o.radius, o.height, 0.0], o.quat] for o in problem.obstacles]
    keys = {"seed": (problem.scene_type, problem.seed),
            "scene": (problem.scene_type, _digest(np.reshape(obstacles, (-1, 11)))),
            "start_goal": (_digest(problem.q_start, problem.goal_pose[:3]),)}
    if "scene_seed" in problem.info:
        keys["scene_seed"] = (problem.scene_type, int(problem.info["scene_seed"]))
    return keys


def row_keys(shard: CompactShard, i: int, rebuild_scene: bool = False) -> dict[str, tuple]:
    """:func:`problem_keys` of row ``i`` from the shard's columns: ``scene_seed`` in place of ``scene`` for a
    rebuilt scene unless ``rebuild_scene`` (then the rebuilt obstacles' ``scene``)."""
    c = shard.columns
    scene_type = SCENE_TYPES[c["scene_type"][i]]
    keys = {"seed": (scene_type, int(c["problem_seed"][i])),
            "start_goal": (_digest(shard.start_goal(i)[0], c["goal_pose"][i]),)}
    seed = shard.rebuilt_scene_seed(i)
    if seed is not None and not rebuild_scene:
        keys["scene_seed"] = (scene_type, seed)
    else:
        kinds, values = shard.obstacle_table(i)
        keys["scene"] = (scene_type, _digest(np.c_[kinds == 0, values]))
    return keys


def _shard_paths(shards) -> list[Path]:
    if isinstance(shards, (str, os.PathLike)):
        shards = [shards]
    out = []
    for p in map(Path, shards):
        out += sorted(p.glob("shard_*.npz")) if p.is_dir() else [p]
    if not out:
        raise ValueError(f"no compact shards in {[str(p) for p in shards]}")
    return out


def check_disjoint(shards, splits: Sequence[str] | None = None, root: str | os.PathLike | None = None,
                   rebuild_scenes: bool = False) -> dict:
    """ValueError, one line naming the shard row, the split problem and the shared key, if any row of
    ``shards`` (compact shard files or directories of them) leaks a problem of ``splits`` (split names in
    ``root``, or paths of problem files such as a study's validation problems; default every available split);
    else {"rows": checked rows, "split_problems": their problems, "splits", "rebuilt_scenes": rows whose scene
    was rebuilt to compare it}. Rebuilt scenes are compared by seed where every split problem records one
    (module docstring), unless ``rebuild_scenes``."""
    names = available_splits(root) if splits is None else [os.fspath(n) for n in splits]
    seen: dict[str, dict] = {kind: {} for kind in LABELS}
    split_problems, seeded = 0, True
    for name in names:
        problems = read_problem_file(name) if Path(name).is_file() else load_split(name, root)
        split_problems += len(problems)
        for j, problem in enumerate(problems):
            keys = problem_keys(problem)
            seeded &= "scene_seed" in keys
            for kind, key in keys.items():
                seen[kind].setdefault(key, (name, j))
    rows = rebuilt = 0
    rebuild = rebuild_scenes or not seeded
    for path in _shard_paths(shards):
        shard = CompactShard(path)
        rebuilt += len(shard.rebuilt_rows) if rebuild else 0
        for i in range(len(shard)):
            for kind, key in row_keys(shard, i, rebuild_scene=rebuild).items():
                if key in seen[kind]:
                    name, j = seen[kind][key]
                    raise ValueError(f"{path}: row {i} shares its {LABELS[kind]} with problem {j} of split "
                                     f"{name!r}: training data leaks a test problem")
        rows += len(shard)
    return {"rows": rows, "split_problems": split_problems, "splits": names, "rebuilt_scenes": rebuilt}
