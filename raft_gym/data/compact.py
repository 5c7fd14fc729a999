"""Compact demonstration shards (``raft-gym generate``'s ``shard_KKKKK.npz``): a demo is stored as what
regenerates it plus what makes loading cheap; point clouds are never stored (they are sampled at load time).

A shard is a zip of ``.npy`` arrays (no object dtype: ``numpy.load(path, allow_pickle=False)`` opens it too)
plus ``meta.json``, written with fixed member order and timestamps, so the same content gives the same bytes.
Columns, N rows in slot order, M primitives, G / H rows with a global / hybrid path, T = 50:

=========================  ===============  ====================================================================
member                     shape, dtype     meaning
=========================  ===============  ====================================================================
``slot``                   (N,) uint32      slot j of the shard the row fills
``attempt``                (N,) uint16      which of the slot's problem seeds filled it (0 = the first)
``problem_seed``           (N,) int64       ``sample_problem(scene_type, problem_type, problem_seed)`` rebuilds
                                            the problem exactly (≈ 0.5 s: IK), the experts' seed too
``scene_type``             (N,) uint8       index into ``meta["labels"]["scene_type"]`` (SCENE_TYPES)
``problem_type``           (N,) uint8       index into ``meta["labels"]["problem_type"]`` (PROBLEM_TYPES)
``q_start`` / ``q_goal``   (N, 7) float64   the problem's start / sampled goal configuration (q_goal NaN: none)
``goal_pose``              (N, 3, 4) f8     top three rows of the goal pose of ``right_gripper``
``num_obstacles``          (N,) uint16      obstacles of the row (upstream order, zero-volume boards kept)
``num_negative_volumes``   (N,) uint8       negative volumes of the row
``primitive_kind``         (M,) uint8       0 cuboid, 1 cylinder
``primitives``             (M, 10) f8       centre xyz, size (cuboid: full dims; cylinder: radius, height, 0),
                                            quaternion wxyz; per row: its obstacles, its target volume, its
                                            negative volumes
``has_global_path``        (N,) bool        whether the row has a global (OMPL) path; ``global_paths`` (G, T, 7)
                                            float32 holds them in row order
``has_hybrid_path``        (N,) bool        the same for the hybrid expert, ``hybrid_paths`` (H, T, 7) float32
``planning_time``          (N,) float32     seconds (machine dependent: left out of row identity)
=========================  ===============  ====================================================================

``meta.json``: ``format`` = FORMAT_NAME, ``version``, ``labels``, ``sequence_length``, ``num_rows`` and the
writer's ``summary`` (the generate shard's settings, stats and timings). Paths are stored as float32 exactly as
given (a loaded path equals the written one bit for bit); primitives, configurations and poses as float64, so
:meth:`CompactShard.problem` rebuilds the sampled problem's geometry without re-running the sampler (≈ 100 µs).
"""
from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass

import numpy as np

from raft_gym.files import write_atomic
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem
from raft_gym.scene.primitives import Cuboid, Cylinder
from raft_gym.scene.scenes import SCENE_TYPES

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "META", "SEQUENCE_LENGTH", "TIMING_COLUMNS", "DemoRow",
           "rows_to_columns", "shard_bytes", "write_compact_shard", "is_compact_shard", "CompactShard"]

FORMAT_NAME = "raft_gym.compact_demos"
FORMAT_VERSION = 1
META = "meta.json"
SEQUENCE_LENGTH = 50
TIMING_COLUMNS = ("planning_time",)
ZIP_TIME = (1980, 1, 1, 0, 0, 0)
#: member → (trailing shape, dtype); a leading "M" / "G" / "H" row count instead of N is checked separately
ROW_COLUMNS = {"slot": ((), np.uint32), "attempt": ((), np.uint16), "problem_seed": ((), np.int64),
               "scene_type": ((), np.uint8), "problem_type": ((), np.uint8), "q_start": ((7,), np.float64),
               "q_goal": ((7,), np.float64), "goal_pose": ((3, 4), np.float64), "num_obstacles": ((), np.uint16),
               "num_negative_volumes": ((), np.uint8), "has_global_path": ((), np.bool_),
               "has_hybrid_path": ((), np.bool_), "planning_time": ((), np.float32)}
OTHER_COLUMNS = {"primitive_kind": ((), np.uint8), "primitives": ((10,), np.float64),
                 "global_paths": ((SEQUENCE_LENGTH, 7), np.float32), "hybrid_paths": ((SEQUENCE_LENGTH, 7), np.float32)}
EXPERT_PATHS = {"global": ("has_global_path", "global_paths"), "hybrid": ("has_hybrid_path", "hybrid_paths")}


@dataclass(frozen=True)
class DemoRow:
    """One demo to write: slot j of its shard, the attempt that filled it, the sampled problem and the
    experts' paths ((T, 7), None = that expert has no demo of it)."""

    slot: int
    attempt: int
    problem: PlanningProblem
    global_path: np.ndarray | None
    hybrid_path: np.ndarray | None
    planning_time: float


def _primitive_row(p: Cuboid | Cylinder) -> tuple[int, np.ndarray]:
    if isinstance(p, Cuboid):
        return 0, np.concatenate([p.center, p.dims, p.quat])
    return 1, np.concatenate([p.center, [p.radius, p.height, 0.0], p.quat])


def _primitive(kind: int, v: np.ndarray) -> Cuboid | Cylinder:
    return Cuboid(v[:3], v[3:6], v[6:]) if kind == 0 else Cylinder(v[:3], v[3], v[4], v[6:])


def _path(x, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    if x.shape != (SEQUENCE_LENGTH, 7) or not np.isfinite(x).all():
        raise ValueError(f"{what} must be a finite ({SEQUENCE_LENGTH}, 7) path, got shape {x.shape} (or NaN / inf)")
    return x


def rows_to_columns(rows: list[DemoRow]) -> dict[str, np.ndarray]:
    """Demo rows → the shard's columns (module docstring)."""
    cols = {k: np.zeros((len(rows), *shape), dtype) for k, (shape, dtype) in ROW_COLUMNS.items()}
    kinds, prims, paths = [], [], {"global": [], "hybrid": []}
    for i, r in enumerate(rows):
        p = r.problem
        cols["slot"][i], cols["attempt"][i], cols["problem_seed"][i] = r.slot, r.attempt, p.seed
        cols["scene_type"][i], cols["problem_type"][i] = SCENE_TYPES.index(p.scene_type), \
            PROBLEM_TYPES.index(p.problem_type)
        cols["q_start"][i] = p.q_start
        cols["q_goal"][i] = np.nan if p.q_goal is None else p.q_goal
        cols["goal_pose"][i] = p.goal_pose[:3]
        cols["num_obstacles"][i], cols["num_negative_volumes"][i] = len(p.obstacles), len(p.negative_volumes)
        for prim in (*p.obstacles, p.target_volume, *p.negative_volumes):
            kind, v = _primitive_row(prim)
            kinds.append(kind)
            prims.append(v)
        for expert, path in (("global", r.global_path), ("hybrid", r.hybrid_path)):
            if path is not None:
                paths[expert].append(_path(path, f"row {i}: {expert} path"))
            cols[EXPERT_PATHS[expert][0]][i] = path is not None
        cols["planning_time"][i] = r.planning_time
    cols["primitive_kind"] = np.array(kinds, np.uint8)
    cols["primitives"] = np.array(prims, np.float64).reshape(-1, 10)
    for expert, (_, key) in EXPERT_PATHS.items():
        cols[key] = np.array(paths[expert], np.float32).reshape(-1, SEQUENCE_LENGTH, 7)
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


def is_compact_shard(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a zip file (the compact layout; HDF5 files start otherwise)."""
    return zipfile.is_zipfile(path)


class CompactShard:
    """A compact shard read into memory and validated (ValueError naming the file and the member).

    ``columns`` (module docstring), ``meta``, ``len()`` = rows; ``problem(i)`` the row's problem,
    ``paths(expert)`` → (rows that have one, (n, T, 7) float32), ``scene_columns()`` the padded Primitives
    fields of all rows, ``identity()`` the columns that decide a row (timings left out)."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        try:
            with zipfile.ZipFile(self.path) as zf:
                self.meta = json.loads(zf.read(META).decode("utf-8"))
                self.columns = {k: np.lib.format.read_array(zf.open(f"{k}.npy"), allow_pickle=False)
                                for k in (*ROW_COLUMNS, *OTHER_COLUMNS)}
        except FileNotFoundError:
            raise
        except (OSError, zipfile.BadZipFile, KeyError, ValueError, UnicodeDecodeError) as e:
            raise ValueError(f"{self.path}: not a readable {FORMAT_NAME} shard ({type(e).__name__}: {e})") from None
        self._validate()
        counts = self.columns["num_obstacles"].astype(np.int64) + 1 + self.columns["num_negative_volumes"]
        self.offsets = np.concatenate([[0], np.cumsum(counts)])

    def _validate(self) -> None:
        meta, cols = self.meta, self.columns
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise ValueError(f"{self.path}: {META} does not name the format {FORMAT_NAME!r}")
        if meta.get("version") != FORMAT_VERSION:
            raise ValueError(f"{self.path}: format version {meta.get('version')!r}, this reader supports "
                             f"{FORMAT_VERSION}")
        n = len(cols["slot"])
        expected = {"primitive_kind": None, "primitives": None,
                    "global_paths": int(cols["has_global_path"].sum()), "hybrid_paths": int(cols["has_hybrid_path"].sum())}
        for key, (shape, dtype) in {**ROW_COLUMNS, **OTHER_COLUMNS}.items():
            v = cols[key]
            rows = n if key in ROW_COLUMNS else expected[key]
            if v.dtype != dtype or v.shape[1:] != shape or (rows is not None and len(v) != rows):
                raise ValueError(f"{self.path}: member {key!r} has shape {v.shape} dtype {v.dtype}, expected "
                                 f"({rows if rows is not None else 'M'}, *{shape}) {np.dtype(dtype)}")
        m = int(cols["num_obstacles"].sum()) + n + int(cols["num_negative_volumes"].sum())
        if len(cols["primitives"]) != m or len(cols["primitive_kind"]) != m:
            raise ValueError(f"{self.path}: {len(cols['primitives'])} primitives, the row counts say {m}")
        if meta.get("num_rows") != n:
            raise ValueError(f"{self.path}: {n} rows, {META} says {meta.get('num_rows')}")
        for key in ("global_paths", "hybrid_paths", "primitives", "q_start", "goal_pose"):
            if not np.isfinite(cols[key]).all():
                raise ValueError(f"{self.path}: member {key!r} contains NaN or inf")
        if (cols["scene_type"] >= len(SCENE_TYPES)).any() or (cols["problem_type"] >= len(PROBLEM_TYPES)).any():
            raise ValueError(f"{self.path}: scene_type / problem_type codes outside the labels")

    def __len__(self) -> int:
        return len(self.columns["slot"])

    @property
    def summary(self) -> dict:
        return self.meta.get("summary", {})

    def identity(self) -> dict[str, np.ndarray]:
        """The columns that decide the rows (everything but the timings)."""
        return {k: v for k, v in self.columns.items() if k not in TIMING_COLUMNS}

    def _row_primitives(self, i: int) -> list:
        lo, hi = self.offsets[i], self.offsets[i + 1]
        return [_primitive(int(k), v) for k, v in zip(self.columns["primitive_kind"][lo:hi],
                                                      self.columns["primitives"][lo:hi])]

    def problem(self, i: int) -> PlanningProblem:
        """Row ``i``'s problem: its obstacles, start, goal pose, target / negative volumes, q_goal and seed as
        sampled (``scene`` and ``info`` are not stored: ``sample_problem`` with the row's seed has them)."""
        if not 0 <= i < len(self):
            raise IndexError(f"{self.path}: row {i} out of range for {len(self)} rows")
        c, prims = self.columns, self._row_primitives(i)
        n_obs = int(c["num_obstacles"][i])
        q_goal = c["q_goal"][i]
        return PlanningProblem(scene_type=SCENE_TYPES[c["scene_type"][i]], problem_type=PROBLEM_TYPES[c["problem_type"][i]],
                               seed=int(c["problem_seed"][i]), obstacles=prims[:n_obs], q_start=c["q_start"][i],
                               goal_pose=np.vstack([c["goal_pose"][i], [0.0, 0.0, 0.0, 1.0]]),
                               target_volume=prims[n_obs], negative_volumes=prims[n_obs + 1:],
                               q_goal=None if np.isnan(q_goal).any() else q_goal)

    def paths(self, expert: str) -> tuple[np.ndarray, np.ndarray]:
        """(rows with an ``expert`` ("global" | "hybrid") path, their (n, T, 7) float32 paths)."""
        has, key = EXPERT_PATHS[expert]
        return np.flatnonzero(self.columns[has]), self.columns[key]

    def scene_columns(self, rows: np.ndarray | None = None, min_width: int = 1) -> dict[str, np.ndarray]:
        """The obstacles of ``rows`` (default all) as padded Primitives fields (``PRIMITIVE_FIELDS`` of
        :mod:`raft_gym.data.hdf5`; float64, widths ≥ ``min_width``, zero-volume boards masked out)."""
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, dtype=np.int64)
        c = self.columns
        starts, counts = self.offsets[rows], c["num_obstacles"][rows].astype(np.int64)
        owner = np.repeat(np.arange(len(rows)), counts)
        index = np.repeat(starts - (np.cumsum(counts) - counts), counts) + np.arange(counts.sum())
        kind, prims = c["primitive_kind"][index], c["primitives"][index]
        out = {}
        for name, code in (("cuboid", 0), ("cylinder", 1)):
            sel = kind == code
            who = owner[sel]
            rank = np.arange(len(who)) - np.searchsorted(who, who) if len(who) else who
            width = max(min_width, int(np.bincount(who, minlength=1).max()) if len(who) else 0)
            v = np.zeros((len(rows), width, 10))
            v[..., 6] = 1.0  # identity quaternions in the padding
            v[who, rank] = prims[sel]
            mask = np.zeros((len(rows), width), bool)
            mask[who, rank] = True
            out.update({f"{name}_centers": v[..., :3], f"{name}_quats": v[..., 6:]})
            if code == 0:
                out.update(cuboid_dims=v[..., 3:6], cuboid_mask=mask & (v[..., 3:6] > 0).all(-1))
            else:
                out.update(cylinder_radii=v[..., 3], cylinder_heights=v[..., 4],
                           cylinder_mask=mask & (v[..., 3] > 0) & (v[..., 4] > 0))
        return out
