"""Writing demonstration files in MπNets' HDF5 layout (:mod:`raft_gym.data.hdf5` describes it): one row per
:class:`DemoRecord`, :class:`DatasetWriter` (atomic through :func:`raft_gym.files.atomic_path`),
:func:`write_shard` and :func:`merge`.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Iterable, Sequence

import h5py
import numpy as np

from raft_gym import __version__
from raft_gym.data.hdf5 import (CUBOID_KEYS, CYLINDER_KEYS, EXPERT_KEYS, EXTRA_SPECS, EXTRAS, FORMAT_NAME,
                                FORMAT_VERSION, LABELLED, SEQUENCE_LENGTH, inspect_layout, open_demo_file)
from raft_gym.files import atomic_path
from raft_gym.problems import PlanningProblem, matrix_to_quat
from raft_gym.scene.primitives import Cuboid, Cylinder
from raft_gym.validate import check_choice, check_int, check_seed

__all__ = ["DemoRecord", "obstacle_columns", "records_to_columns", "DatasetWriter", "write_shard", "merge"]


def obstacle_columns(obstacles: Sequence[Sequence], min_width: int = 0, dtype=np.float32) -> dict[str, np.ndarray]:
    """MπNets' primitive columns (spec §4.1: ``CUBOID_KEYS`` / ``CYLINDER_KEYS``, (R, C | Y, d)) of R obstacle
    lists, zero-padded to the widest row (at least ``min_width``), cuboids and cylinders each in list order."""
    cubs = [[o for o in row if isinstance(o, Cuboid)] for row in obstacles]
    cyls = [[o for o in row if isinstance(o, Cylinder)] for row in obstacles]
    R, C, Y = len(obstacles), max(min_width, *map(len, cubs)), max(min_width, *map(len, cyls))
    out = {k: np.zeros((R, C, d), dtype) for k, d in CUBOID_KEYS.items()}
    out.update({k: np.zeros((R, Y, d), dtype) for k, d in CYLINDER_KEYS.items()})
    for i in range(R):
        for j, c in enumerate(cubs[i]):
            out["cuboid_centers"][i, j], out["cuboid_dims"][i, j], out["cuboid_quaternions"][i, j] = \
                c.center, c.dims, c.quat
        for j, c in enumerate(cyls[i]):
            out["cylinder_centers"][i, j], out["cylinder_quaternions"][i, j] = c.center, c.quat
            out["cylinder_radii"][i, j], out["cylinder_heights"][i, j] = c.radius, c.height
    return out


def _specs(T: int, C: int, Y: int) -> dict[str, tuple[tuple, object]]:
    """Dataset path → (trailing shape, dtype) of a raft_gym file."""
    out = {k: ((T, 7), np.float32) for k in EXPERT_KEYS.values()}
    out.update({k: ((C, d), np.float32) for k, d in CUBOID_KEYS.items()})
    out.update({k: ((Y, d), np.float32) for k, d in CYLINDER_KEYS.items()})
    out.update({f"{EXTRAS}/{k}": v for k, v in EXTRA_SPECS.items()})
    return out


def _pose7(pose) -> np.ndarray:
    """(4, 4) pose or (7,) xyz + wxyz → (7,) with a unit quaternion, w ≥ 0."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape == (4, 4) and np.isfinite(pose).all():
        return np.concatenate([pose[:3, 3], matrix_to_quat(pose[:3, :3])])
    if pose.shape == (7,) and np.isfinite(pose).all() and abs(np.linalg.norm(pose[3:]) - 1) < 1e-3:
        q = pose[3:] / np.linalg.norm(pose[3:])
        return np.concatenate([pose[:3], -q if q[0] < 0 else q])
    raise ValueError(f"goal_pose must be a finite (4, 4) pose or (7,) xyz + unit wxyz, got shape {pose.shape}")


def _trajectory(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 7 or not np.isfinite(x).all():
        raise ValueError(f"{name} must be a finite (T, 7) array, got shape {x.shape} (or NaN / inf)")
    return x


@dataclass
class DemoRecord:
    """One row: a scene (``obstacles``, upstream order, zero-volume boards kept), its problem metadata and
    the experts' trajectories. ``hybrid_solution`` None (or all zeros) = no hybrid demonstration."""

    global_solution: np.ndarray
    obstacles: Sequence[Cuboid | Cylinder]
    scene_type: str
    problem_type: str
    seed: int
    q_start: np.ndarray
    goal_pose: np.ndarray
    expert: str
    planning_time: float
    hybrid_solution: np.ndarray | None = None
    problem_json: str = ""

    def __post_init__(self):
        self.global_solution = _trajectory(self.global_solution, "global_solution")
        if self.hybrid_solution is not None:
            self.hybrid_solution = _trajectory(self.hybrid_solution, "hybrid_solution")
            if self.hybrid_solution.shape != self.global_solution.shape:
                raise ValueError(f"hybrid_solution shape {self.hybrid_solution.shape} differs from "
                                 f"global_solution {self.global_solution.shape}")
        bad = sorted({type(o).__name__ for o in self.obstacles if not isinstance(o, (Cuboid, Cylinder))})
        if bad:
            raise ValueError(f"obstacles must be Cuboid / Cylinder, got {bad}")
        self.obstacles = list(self.obstacles)
        for name, vocab in LABELLED.items():
            v = getattr(self, name)
            if not isinstance(v, str) or not v or (vocab is not None and v not in vocab):
                allowed = f"one of {vocab}" if vocab else "a non-empty string"
                raise ValueError(f"{name} must be {allowed}, got {v!r}")
        check_seed(self.seed)
        self.q_start = np.asarray(self.q_start, dtype=np.float64)
        if self.q_start.shape != (7,) or not np.isfinite(self.q_start).all():
            raise ValueError(f"q_start must be a finite (7,) configuration, got shape {self.q_start.shape}")
        self.goal_pose = _pose7(self.goal_pose)
        if not (np.isfinite(self.planning_time) and self.planning_time >= 0):
            raise ValueError(f"planning_time must be finite and >= 0, got {self.planning_time!r}")
        if not isinstance(self.problem_json, str):
            raise ValueError("problem_json must be a str ('' = not stored)")

    @classmethod
    def from_problem(cls, problem: PlanningProblem, global_solution, hybrid_solution=None, *, expert: str,
                     planning_time: float, store_problem: bool = True) -> "DemoRecord":
        """A record of ``problem`` (its JSON kept for exact replay unless ``store_problem`` is False)."""
        return cls(global_solution=global_solution, obstacles=problem.obstacles, scene_type=problem.scene_type,
                   problem_type=problem.problem_type, seed=problem.seed, q_start=problem.q_start,
                   goal_pose=problem.goal_pose, expert=expert, planning_time=planning_time,
                   hybrid_solution=hybrid_solution,
                   problem_json=json.dumps(problem.to_dict(), allow_nan=False) if store_problem else "")


def records_to_columns(records: Sequence[DemoRecord]) -> dict[str, np.ndarray]:
    """Records → columns (labelled columns as name strings), padded to the widest record."""
    n = len(records)
    T = records[0].global_solution.shape[0]
    scene = obstacle_columns([r.obstacles for r in records])
    C, Y = scene["cuboid_centers"].shape[1], scene["cylinder_centers"].shape[1]
    cols = {k: np.zeros((n, *shape), dtype) for k, (shape, dtype) in _specs(T, C, Y).items()}
    cols.update(scene)
    for i, r in enumerate(records):
        if r.global_solution.shape[0] != T:
            raise ValueError(f"record {i}: trajectory length {r.global_solution.shape[0]} differs from {T}")
        cols["global_solutions"][i] = r.global_solution
        if r.hybrid_solution is not None:
            cols["hybrid_solutions"][i] = r.hybrid_solution
    e = f"{EXTRAS}/"
    for name in ("q_start", "goal_pose", "seed", "planning_time"):
        cols[e + name] = np.array([getattr(r, name) for r in records], dtype=EXTRA_SPECS[name][1])
    for name in (*LABELLED, "problem_json"):
        cols[e + name] = np.array([getattr(r, name) for r in records], dtype=object)
    return cols


def _used_width(columns: dict[str, np.ndarray], keys) -> int:
    """1 + the last primitive slot that holds a non-zero value in any row (0 if none)."""
    nonzero = np.concatenate([columns[k] != 0 for k in keys], axis=2).any(axis=(0, 2))
    return int(np.flatnonzero(nonzero)[-1]) + 1 if nonzero.any() else 0


class DatasetWriter:
    """Appendable, chunked writer of a raft_gym demo file; atomic (a temporary beside ``path``, renamed onto it on close).

    ``append(record | records)`` or ``append_columns(columns)`` (keys as in the layout table, labelled
    columns and ``problem_json`` as strings); rows are buffered and written ``chunk_rows`` at a time.
    ``compression``: "lzf", "gzip" or None. Used as a context manager, an exception aborts (no file at
    ``path``, the temporary removed).
    """

    def __init__(self, path: str | os.PathLike, max_cuboids: int = 40, max_cylinders: int = 40,
                 chunk_rows: int = 64, compression: str | None = "lzf", sequence_length: int = SEQUENCE_LENGTH,
                 attrs: dict | None = None):
        for name, v, lo in (("max_cuboids", max_cuboids, 1), ("max_cylinders", max_cylinders, 1),
                            ("chunk_rows", chunk_rows, 1), ("sequence_length", sequence_length, 2)):
            check_int(name, v, lo)
        check_choice("compression", compression, ("lzf", "gzip", None))
        self.path = os.fspath(path)
        self._publish = ExitStack()  # closing it renames the temporary onto path (atomic_path)
        self.tmp_path = os.fspath(self._publish.enter_context(atomic_path(self.path)))
        self.T, self.C, self.Y = int(sequence_length), int(max_cuboids), int(max_cylinders)
        self.chunk_rows = int(chunk_rows)
        self._specs = _specs(self.T, self.C, self.Y)
        self._labels = {k: list(v or ()) for k, v in LABELLED.items()}
        self._buffer: list[dict[str, np.ndarray]] = []
        self._buffered = self._written = self._used_c = self._used_y = 0
        self._committed = False
        self._file = h5py.File(self.tmp_path, "w")
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        self._file.attrs.update({"format": FORMAT_NAME, "version": FORMAT_VERSION, "created_utc": now,
                                 "creator": f"raft_gym {__version__}", "h5py_version": h5py.__version__,
                                 "hdf5_version": h5py.version.hdf5_version, "python": platform.python_version(),
                                 "sequence_length": self.T})
        try:
            self._file.attrs.update(attrs or {})
        except (TypeError, ValueError) as e:
            self.abort()
            raise ValueError(f"attrs must hold HDF5-storable scalars / strings: {e}") from None
        self._file.create_group(EXTRAS).attrs["description"] = \
            "raft_gym per-row extras; see raft_gym/data/hdf5.py (MπNets keys are at the root)"
        for key, (shape, dtype) in self._specs.items():
            ds = self._file.create_dataset(key, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                           chunks=(self.chunk_rows, *shape), compression=compression)
            if key.split("/")[-1] in LABELLED:
                ds.attrs["labels"] = json.dumps(self._labels[key.split("/")[-1]])

    # ------------------------------------------------------------------ appending
    def append(self, records: DemoRecord | Iterable[DemoRecord]) -> None:
        records = [records] if isinstance(records, DemoRecord) else list(records)
        bad = [i for i, r in enumerate(records) if not isinstance(r, DemoRecord)]
        if bad:
            raise ValueError(f"append needs DemoRecord items; items {bad[:5]} are not")
        if records:
            self.append_columns(records_to_columns(records))

    def append_columns(self, columns: dict[str, np.ndarray]) -> None:
        """Append rows given column-wise; C / Y narrower than the writer's are zero-padded."""
        self._check_open()
        missing, extra = set(self._specs) - set(columns), set(columns) - set(self._specs)
        if missing or extra:
            raise ValueError(f"columns missing {sorted(missing)}, unknown {sorted(extra)}")
        n = len(columns["global_solutions"])
        out = {}
        for key, (shape, dtype) in self._specs.items():
            v = np.asarray(columns[key], dtype=object if key.split("/")[-1] in (*LABELLED, "problem_json") else None)
            if v.shape[:1] != (n,) or v.ndim != 1 + len(shape):
                raise ValueError(f"column {key!r} has shape {v.shape}, expected ({n}, *{shape})")
            if len(shape) == 2 and key not in EXPERT_KEYS.values():  # primitives: pad to C / Y
                if v.shape[2] != shape[1] or v.shape[1] > shape[0]:
                    raise ValueError(f"column {key!r} has shape {v.shape}; at most {shape[0]} primitives of "
                                     f"width {shape[1]} fit this writer")
                v = np.concatenate([v, np.zeros((n, shape[0] - v.shape[1], shape[1]), v.dtype)], axis=1)
            elif v.shape[1:] != shape:
                raise ValueError(f"column {key!r} has shape {v.shape}, expected ({n}, *{shape})")
            if v.dtype != object and not np.isfinite(v).all():
                raise ValueError(f"column {key!r} contains NaN or inf")
            if key.endswith("/seed") and not (np.issubdtype(v.dtype, np.integer) and (v >= 0).all()):
                raise ValueError(f"column {key!r} must hold non-negative integers")
            out[key] = v
        for name, labels in self._labels.items():
            out[f"{EXTRAS}/{name}"] = self._encode(name, labels, out[f"{EXTRAS}/{name}"])
        self._used_c = max(self._used_c, _used_width(out, CUBOID_KEYS))
        self._used_y = max(self._used_y, _used_width(out, CYLINDER_KEYS))
        self._buffer.append(out)
        self._buffered += n
        if self._buffered >= self.chunk_rows:
            self.flush()

    def _encode(self, name: str, labels: list[str], values: np.ndarray) -> np.ndarray:
        codes = np.empty(len(values), np.int16)
        for i, v in enumerate(values):
            if not isinstance(v, str) or not v:
                raise ValueError(f"column {name!r}: row {i} is {v!r}, expected a non-empty string")
            if v not in labels:
                if LABELLED[name] is not None:
                    raise ValueError(f"column {name!r}: {v!r} is not one of {LABELLED[name]}")
                labels.append(v)
            codes[i] = labels.index(v)
        return codes

    def flush(self) -> None:
        """Write the buffered rows to the temporary file."""
        self._check_open()
        if not self._buffer:
            return
        n0, n = self._written, self._buffered
        for key in self._specs:
            ds = self._file[key]
            ds.resize(n0 + n, axis=0)
            ds[n0:] = np.concatenate([b[key] for b in self._buffer])
        for name, labels in self._labels.items():
            self._file[f"{EXTRAS}/{name}"].attrs["labels"] = json.dumps(labels)
        self._buffer, self._buffered, self._written = [], 0, n0 + n
        self._file.flush()

    @property
    def num_rows(self) -> int:
        """Rows appended so far (written or buffered)."""
        return self._written + self._buffered

    # ------------------------------------------------------------------ finishing
    def close(self) -> str:
        """Flush, trim C / Y to the widest row, close and move the file onto ``path``; returns ``path``.
        Closing again is a no-op."""
        if self._committed:
            return self.path
        self.flush()
        for keys, used in ((CUBOID_KEYS, self._used_c), (CYLINDER_KEYS, self._used_y)):
            for key in keys:
                self._file[key].resize(max(used, 1), axis=1)
        self._file.attrs["num_rows"] = self.num_rows
        self._file.close()
        self._file = None
        self._publish.close()
        self._committed = True
        return self.path

    def abort(self) -> None:
        """Drop everything written; nothing appears at ``path``."""
        if self._file is not None:
            self._file.close()
            self._file = None
        aborted = RuntimeError("DatasetWriter aborted")
        self._publish.__exit__(type(aborted), aborted, None)  # atomic_path removes the temporary

    def _check_open(self):
        if self._file is None:
            raise ValueError(f"{self.path}: writer is closed")

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_shard(path: str | os.PathLike, records: Iterable[DemoRecord], **writer_kwargs) -> str:
    """Write ``records`` to ``path`` atomically (all or nothing); returns ``path``."""
    with DatasetWriter(path, **writer_kwargs) as w:
        w.append(records)
    return w.path



def merge(shard_paths: Sequence[str | os.PathLike], out_path: str | os.PathLike, block_rows: int = 4096,
          **writer_kwargs) -> str:
    """Concatenate raft_gym shards (all rows, hybrid zeros kept) into ``out_path`` atomically, padding C / Y
    to the widest shard and re-coding labels; returns ``out_path``."""
    if not shard_paths:
        raise ValueError("merge needs at least one shard")
    paths = [os.fspath(p) for p in shard_paths]
    layouts = []
    for p in paths:
        with open_demo_file(p) as f:
            layouts.append(inspect_layout(f, p, need=None))
    T = {lay.sequence_length for lay in layouts}
    if len(T) != 1:
        raise ValueError(f"shards have different trajectory lengths {sorted(T)}")
    C, Y = max(lay.num_cuboids for lay in layouts), max(lay.num_cylinders for lay in layouts)
    attrs = {"merged_from": json.dumps([[os.path.basename(p), lay.num_rows] for p, lay in zip(paths, layouts)]),
             **writer_kwargs.pop("attrs", {})}
    with DatasetWriter(out_path, max_cuboids=C, max_cylinders=Y, sequence_length=T.pop(), attrs=attrs,
                       **writer_kwargs) as w:
        for p, lay in zip(paths, layouts):
            with h5py.File(p, "r") as f:
                for lo in range(0, lay.num_rows, block_rows):
                    cols = {}
                    for key in _specs(1, 1, 1):
                        ds = f[key].asstr() if key.endswith("problem_json") else f[key]
                        try:
                            cols[key] = ds[lo:lo + block_rows]
                        except OSError as e:
                            raise ValueError(f"{p}: key {key!r}: rows {lo}.. unreadable ({e})") from None
                    for name, labels in lay.labels.items():
                        cols[f"{EXTRAS}/{name}"] = np.array(labels, dtype=object)[cols[f"{EXTRAS}/{name}"]]
                    w.append_columns(cols)
    return w.path
