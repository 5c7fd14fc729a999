"""Writing compact shards (the format is :mod:`raft_gym.data.compact`'s): demo rows → columns → the shard's
bytes. A row's scene is stored as its seed (and neutral draw) and its global path as its vertices only when they
rebuild it bit for bit; otherwise the primitives / dense path are stored. ``upgrade_shard`` rewrites a format 2
shard as format 3.
"""
from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass

import numpy as np

from raft_gym.data.compact import (FORMAT_NAME, FORMAT_VERSION, META, NEUTRAL_COLUMN, OTHER_COLUMNS, ROW_COLUMNS,
                                   SEQUENCE_LENGTH, ZIP_TIME, CompactShard, fingerprint, neutral_draws,
                                   primitive_table, rebuild_global_path, rebuilt_tables, scene_seed, volume_candidates)
from raft_gym.files import write_atomic
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem
from raft_gym.scene.scenes import SCENE_TYPES, generate_scene

__all__ = ["DemoRow", "rows_to_columns", "shard_bytes", "write_compact_shard", "upgrade_shard"]


@dataclass(frozen=True)
class DemoRow:
    """One demo to write: slot j of its shard, the attempt that filled it, the sampled problem and the
    experts' paths ((T, 7), None = that expert has no demo of it); ``global_vertices`` / ``global_deviation``
    (ExpertResult.path / .max_deviation) store the global path as what rebuilds it."""

    slot: int
    attempt: int
    problem: PlanningProblem
    global_path: np.ndarray | None
    hybrid_path: np.ndarray | None
    planning_time: float
    global_vertices: np.ndarray | None = None
    global_deviation: float | None = None


def _scene_from_seed(p: PlanningProblem) -> tuple[int, int, list[int], tuple] | None:
    """(rejected scenes, scene seed, volume codes, primitive table) when the row's scene rebuilds from its seed
    (module docstring), else None."""
    rejected = p.info.get("rejected_scenes")
    if p.scene is None or not isinstance(rejected, int) or not 0 <= rejected < 2**15:
        return None
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(primitive_table(a), primitive_table(b)))  # noqa: E731
    seed = scene_seed(p.scene_type, p.seed, rejected)
    scene = generate_scene(p.scene_type, seed)
    if not same(scene.obstacles, p.obstacles):
        return None
    candidates = volume_candidates(scene, p.goal_pose)
    codes = [next((j for j, c in enumerate(candidates) if same([c], [v])), None)
             for v in (p.target_volume, *p.negative_volumes)]
    if None in codes:
        return None
    kinds, values = primitive_table(scene.obstacles)
    candidates = [primitive_table([c]) for c in candidates]
    return rejected, seed, codes, (np.concatenate([kinds, *(candidates[c][0] for c in codes)]),
                                   np.concatenate([values, *(candidates[c][1] for c in codes)]))


def _path(x, what: str, dtype=np.float32) -> np.ndarray:
    x = np.asarray(x, dtype=dtype)
    if x.shape != (SEQUENCE_LENGTH, 7) or not np.isfinite(x).all():
        raise ValueError(f"{what} must be a finite ({SEQUENCE_LENGTH}, 7) path, got shape {x.shape} (or NaN / inf)")
    return x


def _sparse_global(i: int, r: DemoRow) -> tuple[np.ndarray, float, int]:
    """(interior vertices, deviation, fingerprint) of row ``i``'s global path; ValueError unless they rebuild it."""
    path = _path(r.global_path, f"row {i}: global path", np.float64)
    v = np.asarray(r.global_vertices, dtype=np.float64)
    ends = np.stack([r.problem.q_start, np.full(7, np.nan) if r.problem.q_goal is None else r.problem.q_goal])
    if v.ndim != 2 or v.shape[1:] != (7,) or len(v) < 2 or not np.array_equal(v[[0, -1]], ends):
        raise ValueError(f"row {i}: global_vertices must be (M ≥ 2, 7) from the problem's q_start to its q_goal")
    deviation = float(r.global_deviation)
    if not np.array_equal(rebuild_global_path(v, deviation), path):
        raise ValueError(f"row {i}: the global path is not the retiming of its global_vertices with max_deviation "
                         f"{deviation!r} (raft_gym.data.compact.rebuild_global_path)")
    return v[1:-1], deviation, fingerprint(path)


def rows_to_columns(rows: list[DemoRow]) -> dict[str, np.ndarray]:
    """Demo rows → the shard's columns (module docstring)."""
    cols = {k: np.zeros((len(rows), *shape), dtype) for k, (shape, dtype) in ROW_COLUMNS.items()}
    other = {k: [] for k in OTHER_COLUMNS}
    for i, r in enumerate(rows):
        p = r.problem
        cols["slot"][i], cols["attempt"][i], cols["problem_seed"][i] = r.slot, r.attempt, p.seed
        cols["scene_type"][i], cols["problem_type"][i] = SCENE_TYPES.index(p.scene_type), \
            PROBLEM_TYPES.index(p.problem_type)
        cols["q_start"][i] = p.q_start
        cols["q_goal"][i] = np.nan if p.q_goal is None else p.q_goal
        cols["goal_pose"][i] = p.goal_pose[:3]
        cols["num_obstacles"][i], cols["num_negative_volumes"][i] = len(p.obstacles), len(p.negative_volumes)
        rebuilt = _scene_from_seed(p)
        if rebuilt is None:
            cols["rejected_scenes"][i] = cols["neutral_draw"][i] = -1
            kinds, values = primitive_table([*p.obstacles, p.target_volume, *p.negative_volumes])
            other["primitive_kind"] += list(kinds)
            other["primitives"] += list(values)
        else:
            cols["rejected_scenes"][i], seed, codes, table = rebuilt
            other["volume_codes"] += codes
            cols["scene_check"][i] = fingerprint(*table, cols["q_start"][i], cols["q_goal"][i])
            key = NEUTRAL_COLUMN.get(p.problem_type)
            k = next(iter(np.flatnonzero((neutral_draws(p.scene_type, seed) == cols[key][i]).all(1))), -1) if key else -1
            cols["neutral_draw"][i] = k
            if k >= 0:
                cols[key][i] = 0.0
        if r.global_path is not None and r.global_vertices is not None:
            interior, deviation, h = _sparse_global(i, r)
            cols["global_sparse"][i], other["global_vertices"] = True, other["global_vertices"] + list(interior)
            for key, value in (("global_vertex_counts", len(interior)), ("global_deviation", deviation),
                               ("global_check", h)):
                other[key].append(value)
        elif r.global_path is not None:
            other["global_paths"].append(_path(r.global_path, f"row {i}: global path"))
        if r.hybrid_path is not None:
            other["hybrid_paths"].append(_path(r.hybrid_path, f"row {i}: hybrid path"))
        cols["has_global_path"][i], cols["has_hybrid_path"][i] = r.global_path is not None, r.hybrid_path is not None
        cols["planning_time"][i] = r.planning_time
    for key, (shape, dtype) in OTHER_COLUMNS.items():
        cols[key] = np.array(other[key], dtype).reshape(-1, *shape)
    return cols


def shard_bytes(columns: dict[str, np.ndarray], summary: dict) -> bytes:
    """The shard file's bytes: deflated ``.npy`` members in column order, then ``meta.json`` (fixed times)."""
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "sequence_length": SEQUENCE_LENGTH,
            "labels": {"scene_type": list(SCENE_TYPES), "problem_type": list(PROBLEM_TYPES)},
            "num_rows": len(columns["slot"]), "summary": summary}
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as zf:
        members = [(f"{k}.npy", columns[k]) for k in (*ROW_COLUMNS, *OTHER_COLUMNS)]
        for name, value in [*members, (META, None)]:
            info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
            info.compress_type, info.external_attr = zipfile.ZIP_DEFLATED, 0o644 << 16
            if value is None:
                data = json.dumps(meta, allow_nan=False, sort_keys=True).encode("utf-8")
            else:
                array = io.BytesIO()
                np.lib.format.write_array(array, np.ascontiguousarray(value), allow_pickle=False)
                data = array.getvalue()
            zf.writestr(info, data, compresslevel=9)
    return buffer.getvalue()


def write_compact_shard(path: str | os.PathLike, rows: list[DemoRow], summary: dict) -> bytes:
    """Write ``rows`` (+ ``summary`` in meta.json) to ``path`` atomically; returns the bytes written."""
    data = shard_bytes(rows_to_columns(rows), summary)
    write_atomic(path, data)
    return data


def upgrade_shard(path: str | os.PathLike) -> bool:
    """Rewrite the format 2 shard at ``path`` as format 3 — the same rows, a fingerprint in place of each exact
    hash — atomically; False (nothing written) if it is not format 2. ValueError, nothing written, unless every
    rebuilt row first matches its format 2 hash (run it where the shard rebuilds bit for bit)."""
    shard = CompactShard(path)
    if shard.meta["version"] != 2:
        return False
    rebuilt = shard.rebuilt()  # each row checked against its exact hash
    cols = {k: v.copy() for k, v in shard.columns.items()}
    cols["scene_check"][:] = 0.0  # the writer's value for a stored scene
    for i, table in rebuilt_tables(rebuilt).items():
        cols["scene_check"][i] = fingerprint(*table)
    cols["global_check"] = np.array([fingerprint(p) for p in rebuilt["sparse_paths"]], np.float64)
    write_atomic(path, shard_bytes(cols, shard.summary))
    return True
