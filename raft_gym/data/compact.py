"""Compact demonstration shards (``raft-gym generate``'s ``shard_KKKKK.npz``): a demo is stored as what
regenerates it; point clouds are never stored (they are sampled at load time), nor is what rebuilds cheaply.

A shard is a zip of ``.npy`` arrays (no object dtype: ``numpy.load(path, allow_pickle=False)`` opens it too)
plus ``meta.json``, written with fixed member order and timestamps, so the same content gives the same bytes.
The member table (columns, N rows in slot order) is in ``docs/DATA.md`` § A shard.

``meta.json``: ``format`` = FORMAT_NAME, ``version``, ``labels``, ``sequence_length``, ``num_rows``, the writer's
``summary``. The writer (:mod:`raft_gym.data.compact_write`) stores a row's scene as its seed (and neutral
draw) and its global path as its vertices only when they rebuild bit for bit. Rebuilt rows are checked against
their fingerprints (:func:`fingerprint`; one ValueError line: e.g. another raft_gym build) and kept; ``rebuilt()``
/ ``restore()`` hand them to and take them from a cache (:mod:`raft_gym.data.shard_cache`), checked again.

Format 3 checks a rebuilt row by a tolerant fingerprint, format 2 by a 32-bit hash of its exact bytes — which
differ between machines: OpenBLAS picks its kernels by CPU (e.g. SkylakeX on Intel AVX-512, Haswell on AMD EPYC)
and their dot products round differently, up to 1e-16 in a scene's quaternions and 3e-13 rad in a retimed path.
Format 2 shards are read where they rebuild exactly; ``upgrade_shard`` (``raft-gym upgrade-shards``) turns them
into format 3 on a machine where they do. Format 1 shards (every row stored) are read too.
"""
from __future__ import annotations

import hashlib
import json
import os
import zipfile

import numpy as np

from raft_gym.experts.timing import time_parametrize
from raft_gym.problems import PROBLEM_TYPES, TARGET_CUBE, PlanningProblem, matrix_to_quat
from raft_gym.problems.sampling import NEUTRAL_RANGE, NEUTRAL_TRIES
from raft_gym.robot import NEUTRAL
from raft_gym.scene.primitives import Cuboid, Cylinder
from raft_gym.scene.scenes import SCENE_TYPES, generate_scene

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "META", "SEQUENCE_LENGTH", "TIMING_COLUMNS", "digest", "scene_seed",
           "neutral_draws", "rebuild_global_path", "primitive_table", "volume_candidates", "is_compact_shard",
           "fingerprint", "matches_fingerprint", "rebuilt_tables", "CompactShard"]

FORMAT_NAME = "raft_gym.compact_demos"
FORMAT_VERSION = 3  # 2: exact hashes of the rebuilt rows (read, upgradable); 1: every row stored (read)
READ_VERSIONS = (1, 2, FORMAT_VERSION)
FINGERPRINT_TOLERANCE = 1e-9  # × (1 + Σ|x|): far above BLAS rounding (≤ 1e-12 relative), far below any real change
META = "meta.json"
SEQUENCE_LENGTH = 50
TIMING_COLUMNS = ("planning_time",)
ZIP_TIME = (1980, 1, 1, 0, 0, 0)
#: member → (trailing shape, dtype); members of other lengths than N are checked separately
ROW_COLUMNS = {"slot": ((), np.uint32), "attempt": ((), np.uint16), "problem_seed": ((), np.int64),
               "scene_type": ((), np.uint8), "problem_type": ((), np.uint8), "q_start": ((7,), np.float64),
               "q_goal": ((7,), np.float64), "goal_pose": ((3, 4), np.float64), "num_obstacles": ((), np.uint16),
               "num_negative_volumes": ((), np.uint8), "rejected_scenes": ((), np.int16), "neutral_draw": ((), np.int8),
               "scene_check": ((), np.float64), "has_global_path": ((), np.bool_), "global_sparse": ((), np.bool_),
               "has_hybrid_path": ((), np.bool_), "planning_time": ((), np.float32)}
OTHER_COLUMNS = {"volume_codes": ((), np.uint8), "primitive_kind": ((), np.uint8), "primitives": ((10,), np.float64),
                 "global_vertex_counts": ((), np.uint16), "global_vertices": ((7,), np.float64),
                 "global_deviation": ((), np.float64), "global_check": ((), np.float64),
                 "global_paths": ((SEQUENCE_LENGTH, 7), np.float32), "hybrid_paths": ((SEQUENCE_LENGTH, 7), np.float32)}
REBUILD_MEMBERS = ("rejected_scenes", "neutral_draw", "scene_check", "global_sparse", "volume_codes",
                   "global_vertex_counts", "global_vertices", "global_deviation", "global_check")  # not in format 1
VERSION_2_HASHES = {"scene_check": "scene_hash", "global_check": "global_hash"}  # format 2's member of each check
NEUTRAL_COLUMN = {"neutral_start": "q_start", "neutral_goal": "q_goal"}  # where a problem type's neutral q is
EXPERT_PATHS = {"global": ("has_global_path", "global_paths"), "hybrid": ("has_hybrid_path", "hybrid_paths")}


def digest(*arrays: np.ndarray) -> int:
    """A 32-bit hash (blake2b) of the arrays' little-endian bytes: format 2's check of a rebuilt row."""
    h = hashlib.blake2b(digest_size=4)
    for a in arrays:
        a = np.asarray(a)
        h.update(np.ascontiguousarray(a, a.dtype.newbyteorder("<")).tobytes())
    return int.from_bytes(h.digest(), "little")


def _values(arrays) -> np.ndarray:
    return np.nan_to_num(np.concatenate([np.asarray(a, np.float64).ravel() for a in arrays]), nan=0.0)


def fingerprint(*arrays: np.ndarray) -> float:
    """Σ_j w_j x_j, w_j = 1 + (j mod 61) / 61, over the arrays' values x in order (NaN read as 0): format 3's
    check of a rebuilt row, which :func:`matches_fingerprint` compares with a tolerance."""
    x = _values(arrays)
    return float(((1.0 + (np.arange(x.size) % 61) / 61.0) * x).sum())


def matches_fingerprint(check: float, *arrays: np.ndarray) -> bool:
    """Whether the arrays' fingerprint is ``check`` within FINGERPRINT_TOLERANCE × (1 + Σ|x|): a rebuild that
    differs in the last bits (another CPU's BLAS) passes, one value changed by more than ~1e-7 does not."""
    tolerance = FINGERPRINT_TOLERANCE * (1.0 + np.abs(_values(arrays)).sum())
    return bool(abs(fingerprint(*arrays) - check) <= tolerance)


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


def primitive_table(prims) -> tuple[np.ndarray, np.ndarray]:
    """(kinds (n,) uint8, values (n, 10) float64) of Cuboids / Cylinders (a shard's primitive rows)."""
    rows = [np.concatenate([p.center, p.dims, p.quat]) if isinstance(p, Cuboid) else
            np.concatenate([p.center, [p.radius, p.height, 0.0], p.quat]) for p in prims]
    return (np.array([0 if isinstance(p, Cuboid) else 1 for p in prims], np.uint8),
            np.array(rows, np.float64).reshape(-1, 10))


def _primitive(kind: int, v: np.ndarray) -> Cuboid | Cylinder:
    return Cuboid(v[:3], v[3:6], v[6:]) if kind == 0 else Cylinder(v[:3], v[3], v[4], v[6:])


def volume_candidates(scene, goal_pose: np.ndarray) -> list:
    """The volumes a rebuilt row's ``volume_codes`` index: the target cube at ``goal_pose``, then the scene's."""
    cube = Cuboid(goal_pose[:3, 3], [TARGET_CUBE] * 3, matrix_to_quat(goal_pose[:3, :3]))
    return [cube, *scene.support_volumes, *scene.metadata.get("merged_volumes", [])]


def is_compact_shard(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a zip file (the compact layout; HDF5 files start otherwise)."""
    return zipfile.is_zipfile(path)


def _version_1_defaults(n: int) -> dict[str, np.ndarray]:
    """The members a format 1 shard of ``n`` rows lacks: stored primitives, dense paths."""
    out = {k: np.zeros((0, *OTHER_COLUMNS[k][0]), OTHER_COLUMNS[k][1]) for k in REBUILD_MEMBERS if k in OTHER_COLUMNS}
    return {**out, "rejected_scenes": np.full(n, -1, np.int16), "neutral_draw": np.full(n, -1, np.int8),
            "scene_check": np.zeros(n), "global_sparse": np.zeros(n, bool)}


def _member(version, key: str) -> str | None:
    """The file member holding column ``key`` in a shard of ``version`` (None: not stored)."""
    if version == 1 and key in REBUILD_MEMBERS:
        return None
    return VERSION_2_HASHES.get(key, key) if version == 2 else key


def rebuilt_tables(arrays) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Row → (kinds, values, q_start, q_goal) of :meth:`CompactShard.rebuilt`'s flat arrays (shapes unchecked)."""
    counts = np.asarray(arrays["counts"], np.int64)
    ends = np.cumsum(counts)
    return {int(i): (arrays["kinds"][e - n:e], arrays["values"][e - n:e], arrays["q_start"][k], arrays["q_goal"][k])
            for k, (i, n, e) in enumerate(zip(np.asarray(arrays["rows"]), counts, ends))}


class CompactShard:
    """A compact shard read into memory and validated (ValueError naming the file and the member).

    ``columns`` (module docstring), ``meta``, ``len()`` = rows; ``problem(i)`` the row's problem,
    ``paths(expert)`` → (rows that have one, (n, T, 7) float32), ``scene_columns()`` the padded Primitives
    fields of all rows, ``identity()`` the columns that decide a row (timings left out), ``rebuilt_rows`` the rows
    whose scene rebuilds from its seed. Rebuilt scenes and paths are computed on first use and kept."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        try:
            with zipfile.ZipFile(self.path) as zf:
                self.meta = json.loads(zf.read(META).decode("utf-8"))
                version = self.meta.get("version") if isinstance(self.meta, dict) else None
                members = {k: _member(version, k) for k in (*ROW_COLUMNS, *OTHER_COLUMNS)}
                self.columns = {k: np.lib.format.read_array(zf.open(f"{m}.npy"), allow_pickle=False)
                                for k, m in members.items() if m is not None}
        except FileNotFoundError:
            raise
        except (OSError, zipfile.BadZipFile, KeyError, ValueError, UnicodeDecodeError) as e:
            raise ValueError(f"{self.path}: not a readable {FORMAT_NAME} shard ({type(e).__name__}: {e})") from None
        if version == 1:
            self.columns.update(_version_1_defaults(len(self.columns["slot"])))
        if version == 2:  # the 32-bit hashes as the checks (exact in float64)
            self.columns.update({k: self.columns[k].astype(np.float64) for k in VERSION_2_HASHES
                                 if self.columns[k].dtype == np.uint32})
        self._validate()
        c = self.columns
        stored = c["rejected_scenes"] < 0
        volumes = 1 + c["num_negative_volumes"].astype(np.int64)
        self._offsets = {"primitives": np.concatenate([[0], np.cumsum(np.where(stored, c["num_obstacles"] + volumes, 0))]),
                         "volumes": np.concatenate([[0], np.cumsum(np.where(stored, 0, volumes))]),
                         "vertices": np.concatenate([[0], np.cumsum(c["global_vertex_counts"].astype(np.int64))])}
        self.rebuilt_rows = np.flatnonzero(~stored)  # rows whose scene is rebuilt from its seed
        self._tables: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._sparse: np.ndarray | None = None
        self._paths: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def _validate(self) -> None:
        meta, cols = self.meta, self.columns
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise ValueError(f"{self.path}: {META} does not name the format {FORMAT_NAME!r}")
        if meta.get("version") not in READ_VERSIONS:
            raise ValueError(f"{self.path}: format version {meta.get('version')!r}, this reader supports "
                             f"{', '.join(map(str, READ_VERSIONS))}")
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
                    "global_vertex_counts": s, "global_deviation": s, "global_check": s,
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
        """(kinds, values) of row ``i``'s obstacles, target, negatives; q_start, q_goal: stored or rebuilt (checked)."""
        if i in self._tables:
            return self._tables[i]
        c = self.columns
        q_start, q_goal = self.start_goal(i)
        seed = self.rebuilt_scene_seed(i)
        if seed is None:
            lo, hi = self._offsets["primitives"][i:i + 2]
            return c["primitive_kind"][lo:hi], c["primitives"][lo:hi], q_start, q_goal
        scene = generate_scene(SCENE_TYPES[c["scene_type"][i]], seed)
        candidates = volume_candidates(scene, np.vstack([c["goal_pose"][i], [0.0, 0.0, 0.0, 1.0]]))
        lo, hi = self._offsets["volumes"][i:i + 2]
        table = primitive_table([*scene.obstacles, *(candidates[k] for k in c["volume_codes"][lo:hi]
                                 if k < len(candidates))])
        if not self._table_matches(i, (*table, q_start, q_goal)):
            raise ValueError(f"{self.path}: row {i}: the {SCENE_TYPES[c['scene_type'][i]]} scene rebuilt from problem "
                             f"seed {int(c['problem_seed'][i])} (after {int(c['rejected_scenes'][i])} rejected scenes) "
                             f"does not match its stored check: {self._mismatch('generates other scenes')}")
        self._tables[i] = (*table, q_start, q_goal)
        return self._tables[i]

    def _matches(self, check: np.ndarray, *arrays: np.ndarray) -> bool:
        """Rebuilt ``arrays`` against their stored ``check``: format 2's exact hash, format 3's fingerprint."""
        return digest(*arrays) == check if self.meta["version"] == 2 else matches_fingerprint(check, *arrays)

    def _mismatch(self, what: str) -> str:
        if self.meta["version"] == 2:
            return (f"format 2 checks exact bytes, which this machine's BLAS kernels round differently from the "
                    f"writer's; upgrade the shard (raft-gym upgrade-shards) where it rebuilds, e.g. with the "
                    f"writer's OPENBLAS_CORETYPE")
        return f"this raft_gym / numpy build {what} than the writer's; regenerate the shard with it"

    def _table_matches(self, i: int, row: tuple) -> bool:
        lo, hi = self._offsets["volumes"][i:i + 2]
        return len(row[0]) == self.columns["num_obstacles"][i] + hi - lo and self._matches(self.columns["scene_check"][i], *row)

    def _sparse_paths(self) -> np.ndarray:
        """(S, T, 7) float64: the ``global_sparse`` rows' paths rebuilt from their vertices (checked, kept)."""
        if self._sparse is None:
            c, rows = self.columns, np.flatnonzero(self.columns["global_sparse"])
            paths = np.zeros((len(rows), SEQUENCE_LENGTH, 7))
            for k, i in enumerate(rows):
                lo, hi = self._offsets["vertices"][k:k + 2]
                q_start, q_goal = self._row(i)[2:]
                paths[k] = rebuild_global_path(np.concatenate([q_start[None], c["global_vertices"][lo:hi], q_goal[None]]),
                                               float(c["global_deviation"][k]))
                if not self._matches(c["global_check"][k], paths[k]):
                    raise ValueError(f"{self.path}: row {i}: the global path rebuilt from its vertices does not "
                                     f"match its stored check: {self._mismatch('retimes differently')}")
            self._sparse = paths
        return self._sparse

    def rebuilt(self) -> dict[str, np.ndarray]:
        """What the rows rebuild, as flat arrays for :meth:`restore` (:mod:`raft_gym.data.shard_cache`): ``rows``
        with a rebuilt scene, their table sizes ``counts``, ``kinds`` / ``values``, ``q_start`` / ``q_goal``;
        ``sparse_paths`` (S, T, 7) float64."""
        rows = self.rebuilt_rows
        tables = [self._row(int(i)) for i in rows]
        return {"rows": rows, "counts": np.array([len(t[0]) for t in tables], np.int64),
                "kinds": np.concatenate([np.zeros(0, np.uint8), *(t[0] for t in tables)]),
                "values": np.concatenate([np.zeros((0, 10)), *(t[1] for t in tables)]),
                "q_start": np.array([t[2] for t in tables]).reshape(-1, 7),
                "q_goal": np.array([t[3] for t in tables]).reshape(-1, 7), "sparse_paths": self._sparse_paths()}

    def restore(self, arrays) -> None:
        """Take :meth:`rebuilt`'s ``arrays`` in place of rebuilding; ValueError (nothing taken) unless every row
        matches the shard's own checks."""
        rows, counts = np.asarray(arrays["rows"]), np.asarray(arrays["counts"], np.int64)
        paths = np.asarray(arrays["sparse_paths"], np.float64)
        shapes = {"counts": (len(rows),), "kinds": (int(counts.sum()),), "values": (int(counts.sum()), 10),
                  "q_start": (len(rows), 7), "q_goal": (len(rows), 7),
                  "sparse_paths": (int(self.columns["global_sparse"].sum()), SEQUENCE_LENGTH, 7)}
        if not np.array_equal(rows, self.rebuilt_rows) or \
                any(np.shape(arrays[k]) != shape for k, shape in shapes.items()):
            raise ValueError(f"{self.path}: the rebuilt arrays are not this shard's")
        tables = rebuilt_tables(arrays)
        if not all(self._table_matches(i, row) for i, row in tables.items()) or \
                not all(self._matches(h, p) for p, h in zip(paths, self.columns["global_check"])):
            raise ValueError(f"{self.path}: the rebuilt arrays do not match the shard's checks")
        self._tables, self._sparse, self._paths = tables, paths, {}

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
        paths are rebuilt (≈ 10 ms each, once) and checked against their stored checks."""
        if expert not in self._paths:
            has, key = EXPERT_PATHS[expert]
            c = self.columns
            rows = np.flatnonzero(c[has])
            out = c[key] if expert == "hybrid" else np.zeros((len(rows), SEQUENCE_LENGTH, 7), np.float32)
            if expert == "global":
                sparse = c["global_sparse"][rows]
                out[~sparse] = c["global_paths"]
                out[sparse] = self._sparse_paths()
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
