"""Compact demonstration shards (``raft-gym generate``'s ``shard_KKKKK.npz``): a demo is stored as what
regenerates it; point clouds are never stored (they are sampled at load time), nor is what rebuilds cheaply.

A shard is a zip of ``.npy`` arrays (no object dtype: ``numpy.load(path, allow_pickle=False)`` opens it too)
plus ``meta.json``, written with fixed member order and timestamps, so the same content gives the same bytes.
The member table (columns, N rows in slot order) is in ``docs/DATA.md`` § A shard.

``meta.json``: ``format`` = FORMAT_NAME, ``version``, ``labels``, ``sequence_length``, ``num_rows``, the writer's
``summary``. The writer rebuilds a row's scene from its seed (and neutral draw) and its global path from its
vertices, and stores them that way only when they are bit for bit the given ones. Rebuilt rows are checked
against their hashes (one ValueError line: e.g. another numpy build) and kept; format 1 shards are read.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from dataclasses import dataclass

import numpy as np

from raft_gym.experts.timing import time_parametrize
from raft_gym.files import write_atomic
from raft_gym.problems import PROBLEM_TYPES, TARGET_CUBE, PlanningProblem, matrix_to_quat
from raft_gym.problems.sampling import NEUTRAL_RANGE, NEUTRAL_TRIES
from raft_gym.robot import NEUTRAL
from raft_gym.scene.primitives import Cuboid, Cylinder
from raft_gym.scene.scenes import SCENE_TYPES, generate_scene

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "META", "SEQUENCE_LENGTH", "TIMING_COLUMNS", "DemoRow", "digest",
           "scene_seed", "neutral_draws", "rebuild_global_path", "rows_to_columns", "shard_bytes", "write_compact_shard",
           "is_compact_shard", "CompactShard"]

FORMAT_NAME = "raft_gym.compact_demos"
FORMAT_VERSION = 2  # 1: every row's primitives and dense paths stored (still read)
META = "meta.json"
SEQUENCE_LENGTH = 50
TIMING_COLUMNS = ("planning_time",)
ZIP_TIME = (1980, 1, 1, 0, 0, 0)
#: member → (trailing shape, dtype); members of other lengths than N are checked separately
ROW_COLUMNS = {"slot": ((), np.uint32), "attempt": ((), np.uint16), "problem_seed": ((), np.int64),
               "scene_type": ((), np.uint8), "problem_type": ((), np.uint8), "q_start": ((7,), np.float64),
               "q_goal": ((7,), np.float64), "goal_pose": ((3, 4), np.float64), "num_obstacles": ((), np.uint16),
               "num_negative_volumes": ((), np.uint8), "rejected_scenes": ((), np.int16), "neutral_draw": ((), np.int8),
               "scene_hash": ((), np.uint32), "has_global_path": ((), np.bool_), "global_sparse": ((), np.bool_),
               "has_hybrid_path": ((), np.bool_), "planning_time": ((), np.float32)}
OTHER_COLUMNS = {"volume_codes": ((), np.uint8), "primitive_kind": ((), np.uint8), "primitives": ((10,), np.float64),
                 "global_vertex_counts": ((), np.uint16), "global_vertices": ((7,), np.float64),
                 "global_deviation": ((), np.float64), "global_hash": ((), np.uint32),
                 "global_paths": ((SEQUENCE_LENGTH, 7), np.float32), "hybrid_paths": ((SEQUENCE_LENGTH, 7), np.float32)}
VERSION_2_MEMBERS = ("rejected_scenes", "neutral_draw", "scene_hash", "global_sparse", "volume_codes",
                     "global_vertex_counts", "global_vertices", "global_deviation", "global_hash")
NEUTRAL_COLUMN = {"neutral_start": "q_start", "neutral_goal": "q_goal"}  # where a problem type's neutral q is
EXPERT_PATHS = {"global": ("has_global_path", "global_paths"), "hybrid": ("has_hybrid_path", "hybrid_paths")}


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


def digest(*arrays: np.ndarray) -> int:
    """A 32-bit hash (blake2b) of the arrays' little-endian bytes."""
    h = hashlib.blake2b(digest_size=4)
    for a in arrays:
        a = np.asarray(a)
        h.update(np.ascontiguousarray(a, a.dtype.newbyteorder("<")).tobytes())
    return int.from_bytes(h.digest(), "little")


def scene_seed(scene_type: str, seed: int, rejected_scenes: int) -> int:
    """The seed of the scene ``sample_problem(scene_type, ·, seed)`` uses after ``rejected_scenes`` rejected
    ones: ``seed`` itself, then the draws of ``default_rng([seed, family])``."""
    reseed, out = np.random.default_rng([int(seed), SCENE_TYPES.index(scene_type)]), int(seed)
    for _ in range(rejected_scenes):
        out = int(reseed.integers(2**62))
    return out


def neutral_draws(scene_type: str, seed: int) -> np.ndarray:
    """The (NEUTRAL_TRIES, 7) neutral configurations ``sample_problem`` draws in the scene seeded ``seed``."""
    rng = np.random.default_rng([int(seed), SCENE_TYPES.index(scene_type), 2])
    return NEUTRAL.numpy() + rng.uniform(0.0, NEUTRAL_RANGE, (NEUTRAL_TRIES, 7))


def rebuild_global_path(vertices: np.ndarray, deviation: float) -> np.ndarray:
    """The global expert's (T, 7) float64 trajectory of its simplified path ``vertices`` retimed with corner
    blends of ``deviation`` (:meth:`raft_gym.experts.GlobalExpert._time_and_verify`'s passing retry)."""
    return time_parametrize(vertices, max_deviation=deviation).aligned(SEQUENCE_LENGTH - 1).resample(SEQUENCE_LENGTH)[0]


def _table(prims) -> tuple[np.ndarray, np.ndarray]:
    """(kinds (n,) uint8, values (n, 10) float64) of Cuboids / Cylinders."""
    rows = [np.concatenate([p.center, p.dims, p.quat]) if isinstance(p, Cuboid) else
            np.concatenate([p.center, [p.radius, p.height, 0.0], p.quat]) for p in prims]
    return (np.array([0 if isinstance(p, Cuboid) else 1 for p in prims], np.uint8),
            np.array(rows, np.float64).reshape(-1, 10))


def _primitive(kind: int, v: np.ndarray) -> Cuboid | Cylinder:
    return Cuboid(v[:3], v[3:6], v[6:]) if kind == 0 else Cylinder(v[:3], v[3], v[4], v[6:])


def _volume_candidates(scene, goal_pose: np.ndarray) -> list:
    cube = Cuboid(goal_pose[:3, 3], [TARGET_CUBE] * 3, matrix_to_quat(goal_pose[:3, :3]))
    return [cube, *scene.support_volumes, *scene.metadata.get("merged_volumes", [])]


def _scene_from_seed(p: PlanningProblem) -> tuple[int, int, list[int], tuple] | None:
    """(rejected scenes, scene seed, volume codes, primitive table) when the row's scene rebuilds from its seed
    (module docstring), else None."""
    rejected = p.info.get("rejected_scenes")
    if p.scene is None or not isinstance(rejected, int) or not 0 <= rejected < 2**15:
        return None
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(_table(a), _table(b)))  # noqa: E731
    seed = scene_seed(p.scene_type, p.seed, rejected)
    scene = generate_scene(p.scene_type, seed)
    if not same(scene.obstacles, p.obstacles):
        return None
    candidates = _volume_candidates(scene, p.goal_pose)
    codes = [next((j for j, c in enumerate(candidates) if same([c], [v])), None)
             for v in (p.target_volume, *p.negative_volumes)]
    if None in codes:
        return None
    kinds, values = _table(scene.obstacles)
    candidates = [_table([c]) for c in candidates]
    return rejected, seed, codes, (np.concatenate([kinds, *(candidates[c][0] for c in codes)]),
                                   np.concatenate([values, *(candidates[c][1] for c in codes)]))


def _path(x, what: str, dtype=np.float32) -> np.ndarray:
    x = np.asarray(x, dtype=dtype)
    if x.shape != (SEQUENCE_LENGTH, 7) or not np.isfinite(x).all():
        raise ValueError(f"{what} must be a finite ({SEQUENCE_LENGTH}, 7) path, got shape {x.shape} (or NaN / inf)")
    return x


def _sparse_global(i: int, r: DemoRow) -> tuple[np.ndarray, float, int]:
    """(interior vertices, deviation, hash) of row ``i``'s global path; ValueError unless they rebuild it."""
    path = _path(r.global_path, f"row {i}: global path", np.float64)
    v = np.asarray(r.global_vertices, dtype=np.float64)
    ends = np.stack([r.problem.q_start, np.full(7, np.nan) if r.problem.q_goal is None else r.problem.q_goal])
    if v.ndim != 2 or v.shape[1:] != (7,) or len(v) < 2 or not np.array_equal(v[[0, -1]], ends):
        raise ValueError(f"row {i}: global_vertices must be (M ≥ 2, 7) from the problem's q_start to its q_goal")
    deviation = float(r.global_deviation)
    if digest(rebuild_global_path(v, deviation)) != digest(path):
        raise ValueError(f"row {i}: the global path is not the retiming of its global_vertices with max_deviation "
                         f"{deviation!r} (raft_gym.data.compact.rebuild_global_path)")
    return v[1:-1], deviation, digest(path)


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
            kinds, values = _table([*p.obstacles, p.target_volume, *p.negative_volumes])
            other["primitive_kind"] += list(kinds)
            other["primitives"] += list(values)
        else:
            cols["rejected_scenes"][i], seed, codes, table = rebuilt
            other["volume_codes"] += codes
            cols["scene_hash"][i] = digest(*table, cols["q_start"][i], cols["q_goal"][i])
            key = NEUTRAL_COLUMN.get(p.problem_type)
            k = next(iter(np.flatnonzero((neutral_draws(p.scene_type, seed) == cols[key][i]).all(1))), -1) if key else -1
            cols["neutral_draw"][i] = k
            if k >= 0:
                cols[key][i] = 0.0
        if r.global_path is not None and r.global_vertices is not None:
            interior, deviation, h = _sparse_global(i, r)
            cols["global_sparse"][i], other["global_vertices"] = True, other["global_vertices"] + list(interior)
            for key, value in (("global_vertex_counts", len(interior)), ("global_deviation", deviation),
                               ("global_hash", h)):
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


def is_compact_shard(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a zip file (the compact layout; HDF5 files start otherwise)."""
    return zipfile.is_zipfile(path)


def _version_1_defaults(n: int) -> dict[str, np.ndarray]:
    """The version 2 members of a version 1 shard of ``n`` rows: stored primitives, dense paths."""
    out = {k: np.zeros((0, *OTHER_COLUMNS[k][0]), OTHER_COLUMNS[k][1]) for k in VERSION_2_MEMBERS if k in OTHER_COLUMNS}
    return {**out, "rejected_scenes": np.full(n, -1, np.int16), "neutral_draw": np.full(n, -1, np.int8),
            "scene_hash": np.zeros(n, np.uint32), "global_sparse": np.zeros(n, bool)}


class CompactShard:
    """A compact shard read into memory and validated (ValueError naming the file and the member).

    ``columns`` (module docstring), ``meta``, ``len()`` = rows; ``problem(i)`` the row's problem,
    ``paths(expert)`` → (rows that have one, (n, T, 7) float32), ``scene_columns()`` the padded Primitives
    fields of all rows, ``identity()`` the columns that decide a row (timings left out). Rebuilt scenes and
    paths are computed on first use and kept."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        try:
            with zipfile.ZipFile(self.path) as zf:
                self.meta = json.loads(zf.read(META).decode("utf-8"))
                version = self.meta.get("version") if isinstance(self.meta, dict) else None
                names = [k for k in (*ROW_COLUMNS, *OTHER_COLUMNS) if version != 1 or k not in VERSION_2_MEMBERS]
                self.columns = {k: np.lib.format.read_array(zf.open(f"{k}.npy"), allow_pickle=False) for k in names}
        except FileNotFoundError:
            raise
        except (OSError, zipfile.BadZipFile, KeyError, ValueError, UnicodeDecodeError) as e:
            raise ValueError(f"{self.path}: not a readable {FORMAT_NAME} shard ({type(e).__name__}: {e})") from None
        if version == 1:
            self.columns.update(_version_1_defaults(len(self.columns["slot"])))
        self._validate()
        c = self.columns
        stored = c["rejected_scenes"] < 0
        volumes = 1 + c["num_negative_volumes"].astype(np.int64)
        self._offsets = {"primitives": np.concatenate([[0], np.cumsum(np.where(stored, c["num_obstacles"] + volumes, 0))]),
                         "volumes": np.concatenate([[0], np.cumsum(np.where(stored, 0, volumes))]),
                         "vertices": np.concatenate([[0], np.cumsum(c["global_vertex_counts"].astype(np.int64))])}
        self._tables: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._paths: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def _validate(self) -> None:
        meta, cols = self.meta, self.columns
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise ValueError(f"{self.path}: {META} does not name the format {FORMAT_NAME!r}")
        if meta.get("version") not in (1, FORMAT_VERSION):
            raise ValueError(f"{self.path}: format version {meta.get('version')!r}, this reader supports 1 and "
                             f"{FORMAT_VERSION}")
        n = len(cols["slot"])
        for key, (shape, dtype) in ROW_COLUMNS.items():
            v = cols[key]
            if v.dtype != dtype or v.shape != (n, *shape):
                raise ValueError(f"{self.path}: member {key!r} has shape {v.shape} dtype {v.dtype}, expected "
                                 f"{(n, *shape)} {np.dtype(dtype)}")
        stored, sparse, s = cols["rejected_scenes"] < 0, cols["global_sparse"], int(cols["global_sparse"].sum())
        volumes = 1 + cols["num_negative_volumes"].astype(np.int64)
        prims = int((cols["num_obstacles"] + volumes)[stored].sum())
        expected = {"volume_codes": int(volumes[~stored].sum()), "primitive_kind": prims, "primitives": prims,
                    "global_vertex_counts": s, "global_deviation": s, "global_hash": s,
                    "global_vertices": int(cols["global_vertex_counts"].sum()),
                    "hybrid_paths": int(cols["has_hybrid_path"].sum()),
                    "global_paths": int((cols["has_global_path"] & ~sparse).sum())}
        for key, (shape, dtype) in OTHER_COLUMNS.items():  # the counts come before the vertices
            v, rows = cols[key], expected[key]
            if v.dtype != dtype or v.shape != (rows, *shape):
                raise ValueError(f"{self.path}: member {key!r} has shape {v.shape} dtype {v.dtype}, expected "
                                 f"{(rows, *shape)} {np.dtype(dtype)}")
        if meta.get("num_rows") != n:
            raise ValueError(f"{self.path}: {n} rows, {META} says {meta.get('num_rows')}")
        draw = cols["neutral_draw"]
        if (sparse & ~cols["has_global_path"]).any() or (cols["rejected_scenes"] < -1).any() or (draw >= NEUTRAL_TRIES).any() \
                or ((draw >= 0) & (stored | (cols["problem_type"] == PROBLEM_TYPES.index("task_oriented")))).any():
            raise ValueError(f"{self.path}: global_sparse without a global path, rejected_scenes < -1, or neutral_draw "
                             f"≥ {NEUTRAL_TRIES}, on a stored scene or on a task_oriented row")
        for key in ("global_paths", "hybrid_paths", "primitives", "q_start", "goal_pose", "global_vertices",
                    "global_deviation"):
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

    def rebuilt_scene_seed(self, i: int) -> int | None:
        """The seed whose ``generate_scene(scene_type, ·)`` is row ``i``'s scene; None where its primitives are
        stored."""
        c = self.columns
        rejected = int(c["rejected_scenes"][i])
        if rejected < 0:
            return None
        return scene_seed(SCENE_TYPES[c["scene_type"][i]], int(c["problem_seed"][i]), rejected)

    def start_goal(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Row ``i``'s q_start, q_goal (NaN: none): stored, or the neutral draw of its scene seed (no scene is
        built)."""
        c = self.columns
        q_start, q_goal = c["q_start"][i].copy(), c["q_goal"][i].copy()
        if c["neutral_draw"][i] >= 0:
            scene_type = SCENE_TYPES[c["scene_type"][i]]
            q = neutral_draws(scene_type, self.rebuilt_scene_seed(i))[c["neutral_draw"][i]]
            {"q_start": q_start, "q_goal": q_goal}[NEUTRAL_COLUMN[PROBLEM_TYPES[c["problem_type"][i]]]][:] = q
        return q_start, q_goal

    def obstacle_table(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(kinds, values) of row ``i``'s obstacles (``primitive_kind`` / ``primitives`` rows): stored or rebuilt."""
        kinds, values, _, _ = self._row(i)
        n = int(self.columns["num_obstacles"][i])
        return kinds[:n], values[:n]

    def _row(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(kinds, values) of row ``i``'s obstacles, target, negatives; q_start, q_goal: stored or rebuilt (hash-checked)."""
        if i in self._tables:
            return self._tables[i]
        c = self.columns
        q_start, q_goal = self.start_goal(i)
        seed = self.rebuilt_scene_seed(i)
        if seed is None:
            lo, hi = self._offsets["primitives"][i:i + 2]
            return c["primitive_kind"][lo:hi], c["primitives"][lo:hi], q_start, q_goal
        scene_type = SCENE_TYPES[c["scene_type"][i]]
        scene = generate_scene(scene_type, seed)
        candidates = _volume_candidates(scene, np.vstack([c["goal_pose"][i], [0.0, 0.0, 0.0, 1.0]]))
        lo, hi = self._offsets["volumes"][i:i + 2]
        table = _table([*scene.obstacles, *(candidates[k] for k in c["volume_codes"][lo:hi] if k < len(candidates))])
        if len(table[0]) != c["num_obstacles"][i] + hi - lo or digest(*table, q_start, q_goal) != c["scene_hash"][i]:
            raise ValueError(f"{self.path}: row {i}: the {scene_type} scene rebuilt from problem seed "
                             f"{int(c['problem_seed'][i])} (after {int(c['rejected_scenes'][i])} rejected scenes) "
                             f"does not match its stored hash: this numpy / raft_gym build generates other scenes "
                             f"than the writer's; regenerate the shard with it")
        self._tables[i] = (*table, q_start, q_goal)
        return self._tables[i]

    def problem(self, i: int) -> PlanningProblem:
        """Row ``i``'s problem: its obstacles, start, goal pose, target / negative volumes, q_goal and seed as
        sampled, and in ``info`` the ``scene_seed`` of a rebuilt scene (``scene`` and the rest of ``info`` are not
        stored: ``sample_problem`` with the row's seed has them)."""
        if not 0 <= i < len(self):
            raise IndexError(f"{self.path}: row {i} out of range for {len(self)} rows")
        c, (kinds, values, q_start, q_goal) = self.columns, self._row(i)
        prims, n_obs = [_primitive(int(k), v) for k, v in zip(kinds, values)], int(c["num_obstacles"][i])
        seed = self.rebuilt_scene_seed(i)
        return PlanningProblem(scene_type=SCENE_TYPES[c["scene_type"][i]], problem_type=PROBLEM_TYPES[c["problem_type"][i]],
                               seed=int(c["problem_seed"][i]), obstacles=prims[:n_obs], q_start=q_start,
                               goal_pose=np.vstack([c["goal_pose"][i], [0.0, 0.0, 0.0, 1.0]]),
                               target_volume=prims[n_obs], negative_volumes=prims[n_obs + 1:],
                               q_goal=None if np.isnan(q_goal).any() else q_goal,
                               info={} if seed is None else {"scene_seed": seed})

    def paths(self, expert: str) -> tuple[np.ndarray, np.ndarray]:
        """(rows with an ``expert`` ("global" | "hybrid") path, their (n, T, 7) float32 paths); sparse global
        paths are rebuilt (≈ 10 ms each, once) and checked against their hashes."""
        if expert not in self._paths:
            has, key = EXPERT_PATHS[expert]
            c = self.columns
            rows = np.flatnonzero(c[has])
            out = c[key] if expert == "hybrid" else np.zeros((len(rows), SEQUENCE_LENGTH, 7), np.float32)
            if expert == "global":
                sparse = c["global_sparse"][rows]
                out[~sparse] = c["global_paths"]
                for k, (i, j) in enumerate(zip(rows[sparse], np.flatnonzero(sparse))):
                    lo, hi = self._offsets["vertices"][k:k + 2]
                    vertices = np.concatenate([self._row(i)[2][None], c["global_vertices"][lo:hi], self._row(i)[3][None]])
                    path = rebuild_global_path(vertices, float(c["global_deviation"][k]))
                    if digest(path) != c["global_hash"][k]:
                        raise ValueError(f"{self.path}: row {i}: the global path rebuilt from its vertices does not "
                                         f"match its stored hash: this numpy / raft_gym build retimes differently "
                                         f"from the writer's; regenerate the shard with it")
                    out[j] = path
            self._paths[expert] = rows, out
        return self._paths[expert]

    def scene_columns(self, rows: np.ndarray | None = None, min_width: int = 1) -> dict[str, np.ndarray]:
        """The obstacles of ``rows`` (default all) as padded Primitives fields (``PRIMITIVE_FIELDS`` of
        :mod:`raft_gym.data.hdf5`; float64, widths ≥ ``min_width``, zero-volume boards masked out)."""
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, dtype=np.int64)
        counts = self.columns["num_obstacles"][rows].astype(np.int64)
        tables = [self._row(int(r)) for r in rows]
        owner = np.repeat(np.arange(len(rows)), counts)
        kind = np.concatenate([np.zeros(0, np.uint8), *(t[0][:n] for t, n in zip(tables, counts))])
        prims = np.concatenate([np.zeros((0, 10)), *(t[1][:n] for t, n in zip(tables, counts))])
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
