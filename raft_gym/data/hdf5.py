"""Demonstration datasets in MπNets' HDF5 layout (benchmark spec §4.1) plus raft_gym's per-row extras.

Layout (one row = one trajectory with its scene; every MπNets key float32, N rows):

====================================  ============  ==============================================
key                                   shape         notes
====================================  ============  ==============================================
``global_solutions``                  (N, T, 7)     joint angles, T = 50
``hybrid_solutions``                  (N, T, 7)     all zeros where the hybrid expert is absent/failed
``cuboid_centers`` / ``cuboid_dims``  (N, C, 3)     world xyz / full side lengths (0 = padding or a
                                                    zero-volume merged-cubby board)
``cuboid_quaternions``                (N, C, 4)     w, x, y, z; padding rows all zero (as upstream)
``cylinder_centers``                  (N, Y, 3)     axis = local z
``cylinder_radii`` / ``_heights``     (N, Y, 1)
``cylinder_quaternions``              (N, Y, 4)     w, x, y, z; padding rows all zero
====================================  ============  ==============================================

raft_gym's extras live in the group ``raft_gym/`` so the root holds exactly MπNets' keys:
``scene_type``, ``problem_type``, ``expert`` (N,) int16 codes, each dataset's attribute ``labels`` a JSON
list (code = index); ``q_start`` (N, 7) float64; ``goal_pose`` (N, 7) float64 = xyz + quaternion
(w, x, y, z), w ≥ 0; ``seed`` (N,) int64; ``planning_time`` (N,) float32 seconds; ``problem_json`` (N,)
UTF-8 strings, ``PlanningProblem.to_dict`` as JSON for exact replay ("" when not stored; HDF5 filters do
not compress variable-length strings, so this column costs its full size). File attributes:
``format`` = FORMAT_NAME, ``version``, ``created_utc``, ``creator``, ``h5py_version``, ``hdf5_version``,
``sequence_length``, ``num_rows`` and any caller attributes. C and Y are trimmed on close to the widest
row (at least 1), as upstream's merge pads to the largest scene.

Writers write ``<path>.tmp`` and ``os.replace`` it onto ``path`` on close, so a killed writer never leaves
a partial file at ``path``. Readers validate on open and raise ValueError naming the file and the key;
they also read the original MπNets files (MπNets keys only; no cylinder keys ⇒ one zero dummy cylinder,
as upstream's loader).
"""
from __future__ import annotations

import datetime
import json
import os
import platform
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import h5py
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from raft_gym import __version__
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, matrix_to_quat
from raft_gym.robot import fk
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives
from raft_gym.scene.scenes import SCENE_TYPES

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "SEQUENCE_LENGTH", "EXPERT_KEYS", "PRIMITIVE_FIELDS", "DemoRecord",
           "DatasetWriter", "DatasetReader", "Layout", "write_shard", "merge"]

FORMAT_NAME = "raft_gym.demos"
FORMAT_VERSION = 1
SEQUENCE_LENGTH = 50  # spec §3.1
EXTRAS = "raft_gym"
EXPERT_KEYS = {"global": "global_solutions", "hybrid": "hybrid_solutions"}
CUBOID_KEYS = {"cuboid_centers": 3, "cuboid_dims": 3, "cuboid_quaternions": 4}
CYLINDER_KEYS = {"cylinder_centers": 3, "cylinder_radii": 1, "cylinder_heights": 1, "cylinder_quaternions": 4}
LABELLED = {"scene_type": SCENE_TYPES, "problem_type": PROBLEM_TYPES, "expert": None}  # None: open vocabulary
EXTRA_SPECS = {"q_start": ((7,), np.float64), "goal_pose": ((7,), np.float64), "seed": ((), np.int64),
               "planning_time": ((), np.float32), **{k: ((), np.int16) for k in LABELLED},
               "problem_json": ((), h5py.string_dtype("utf-8"))}
PRIMITIVE_FIELDS = ("cuboid_centers", "cuboid_dims", "cuboid_quats", "cuboid_mask", "cylinder_centers",
                    "cylinder_radii", "cylinder_heights", "cylinder_quats", "cylinder_mask")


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
        if isinstance(self.seed, (bool, np.bool_)) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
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


def _records_to_columns(records: Sequence[DemoRecord]) -> dict[str, np.ndarray]:
    """Records → columns (labelled columns as name strings), padded to the widest record."""
    n = len(records)
    T = records[0].global_solution.shape[0]
    cubs = [[o for o in r.obstacles if isinstance(o, Cuboid)] for r in records]
    cyls = [[o for o in r.obstacles if isinstance(o, Cylinder)] for r in records]
    C, Y = max(map(len, cubs)), max(map(len, cyls))
    cols = {k: np.zeros((n, *shape), dtype) for k, (shape, dtype) in _specs(T, C, Y).items()}
    for i, r in enumerate(records):
        if r.global_solution.shape[0] != T:
            raise ValueError(f"record {i}: trajectory length {r.global_solution.shape[0]} differs from {T}")
        cols["global_solutions"][i] = r.global_solution
        if r.hybrid_solution is not None:
            cols["hybrid_solutions"][i] = r.hybrid_solution
        for j, c in enumerate(cubs[i]):
            cols["cuboid_centers"][i, j], cols["cuboid_dims"][i, j], cols["cuboid_quaternions"][i, j] = \
                c.center, c.dims, c.quat
        for j, c in enumerate(cyls[i]):
            cols["cylinder_centers"][i, j], cols["cylinder_quaternions"][i, j] = c.center, c.quat
            cols["cylinder_radii"][i, j], cols["cylinder_heights"][i, j] = c.radius, c.height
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
    """Appendable, chunked writer of a raft_gym demo file; atomic (``<path>.tmp`` → ``path`` on close).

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
            if not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        if compression not in ("lzf", "gzip", None):
            raise ValueError(f"compression must be 'lzf', 'gzip' or None, got {compression!r}")
        self.path, self.tmp_path = os.fspath(path), os.fspath(path) + ".tmp"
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
            self.append_columns(_records_to_columns(records))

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
        with open(self.tmp_path, "rb") as f:
            os.fsync(f.fileno())
        os.replace(self.tmp_path, self.path)
        self._committed = True
        try:
            dir_fd = os.open(os.path.dirname(os.path.abspath(self.path)), os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError:  # directories cannot be fsync'ed on every platform
            pass
        return self.path

    def abort(self) -> None:
        """Drop everything written; nothing appears at ``path``."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if os.path.exists(self.tmp_path):
            os.remove(self.tmp_path)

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


# ---------------------------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class Layout:
    """What validation found: rows N, trajectory length T, primitive widths C / Y (Y = 1 for a file
    without cylinder keys), solution keys present, whether cylinders / raft_gym extras are stored."""

    num_rows: int
    sequence_length: int
    num_cuboids: int
    num_cylinders: int
    solution_keys: tuple[str, ...]
    has_cylinders: bool
    has_extras: bool
    labels: dict


def _open(path: str) -> h5py.File:
    if not os.path.exists(path):
        raise FileNotFoundError(path)
    try:
        return h5py.File(path, "r")
    except OSError as e:  # truncated or not HDF5
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from None


def _inspect(f: h5py.File, path: str, need: str | None) -> Layout:
    """Validate keys, shapes and dtypes; ``need`` = the solution key that must exist (None: a raft_gym
    file with everything)."""
    def fail(key, msg):
        raise ValueError(f"{path}: key {key!r}: {msg}")

    fmt = f.attrs.get("format")
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    ours = fmt == FORMAT_NAME
    if fmt is not None and not ours:
        raise ValueError(f"{path}: format attribute {fmt!r}; expected {FORMAT_NAME!r} or an MπNets file (none)")
    if ours and f.attrs.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {f.attrs.get('version')!r}, this reader supports {FORMAT_VERSION}")
    if need is None and not ours:
        raise ValueError(f"{path}: not a {FORMAT_NAME} file (missing 'format' attribute)")
    has_cyl = [k in f for k in CYLINDER_KEYS]
    if any(has_cyl) and not all(has_cyl):
        fail(list(CYLINDER_KEYS)[has_cyl.index(False)], "missing while other cylinder keys are present")
    sol_keys = tuple(k for k in EXPERT_KEYS.values() if k in f or ours or k == need)
    width = {**{k: 7 for k in sol_keys}, **CUBOID_KEYS, **(CYLINDER_KEYS if all(has_cyl) else {})}
    shapes = {}
    for key, w in width.items():
        ds = f.get(key)
        if not isinstance(ds, h5py.Dataset):
            fail(key, "missing" if ds is None else "is not a dataset")
        if ds.dtype.kind != "f":
            fail(key, f"dtype {ds.dtype} is not floating point")
        if ds.ndim != 3 or ds.shape[2] != w:
            fail(key, f"shape {ds.shape}, expected (N, *, {w})")
        shapes[key] = ds.shape
    extras = {}
    if ours:
        for name, (shape, dtype) in EXTRA_SPECS.items():
            key = f"{EXTRAS}/{name}"
            ds = f.get(key)
            if not isinstance(ds, h5py.Dataset):
                fail(key, "missing" if ds is None else "is not a dataset")
            if ds.shape[1:] != shape or np.dtype(dtype).kind != ds.dtype.kind:
                fail(key, f"shape {ds.shape} dtype {ds.dtype}, expected (N, *{shape}) of kind {np.dtype(dtype).kind}")
            shapes[key] = ds.shape
        for name in LABELLED:
            key = f"{EXTRAS}/{name}"
            try:
                labels = json.loads(f[key].attrs["labels"])
            except (KeyError, TypeError, json.JSONDecodeError):
                fail(key, "has no JSON 'labels' attribute")
            codes = f[key][()]
            if codes.size and (codes.min() < 0 or codes.max() >= len(labels)):
                fail(key, f"codes outside the {len(labels)} labels")
            extras[name] = tuple(labels)
    ref = need or sol_keys[0]
    odd = [k for k, s in shapes.items() if s[0] != shapes[ref][0]]
    if odd:
        fail(odd[0], f"row counts differ: {shapes[odd[0]][0]} rows, {ref!r} has {shapes[ref][0]}")
    for group in (sol_keys, CUBOID_KEYS, CYLINDER_KEYS if all(has_cyl) else ()):
        dims = {k: shapes[k][1] for k in group}
        if len(set(dims.values())) > 1:
            fail(list(group)[-1], f"second dimension differs within {dims}")
    return Layout(num_rows=shapes[ref][0], sequence_length=shapes[ref][1], num_cuboids=shapes["cuboid_centers"][1],
                  num_cylinders=shapes["cylinder_centers"][1] if all(has_cyl) else 1, solution_keys=sol_keys,
                  has_cylinders=all(has_cyl), has_extras=ours, labels=extras)


def _scan(f: h5py.File, path: str, key: str, block: int) -> np.ndarray:
    """Stream ``key``: ValueError on NaN / inf, else the (N,) mask of rows that are not all zeros."""
    ds = f[key]
    mask = np.empty(ds.shape[0], dtype=bool)
    for lo in range(0, ds.shape[0], block):
        try:
            x = ds[lo:lo + block]
        except OSError as e:
            raise ValueError(f"{path}: key {key!r}: rows {lo}..{lo + block} unreadable ({e})") from None
        finite = np.isfinite(x).all(axis=(1, 2))
        if not finite.all():
            raise ValueError(f"{path}: key {key!r}: row {lo + int(np.argmin(finite))} contains NaN or inf")
        mask[lo:lo + len(x)] = (x != 0).any(axis=(1, 2))
    return mask


def _fix_quats(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero (padding) quaternions → (1, 0, 0, 0), others normalised; also the mask of non-padding rows."""
    zero = np.isclose(q, 0).all(axis=-1)
    q = np.where(zero[..., None], np.array([1.0, 0, 0, 0], q.dtype), q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True), ~zero


class DatasetReader:
    """Lazy reader of a raft_gym or original MπNets demo file; item i = the i-th row whose ``expert``
    trajectory (``"global"`` | ``"hybrid"``) is not all zeros.

    Validates on open (keys, shapes, dtypes, and a streaming pass over the selected solutions that rejects
    NaN / inf). The HDF5 handle is opened lazily per process, so the reader can be pickled into
    DataLoader workers. Items (numpy; ``get_batch`` stacks them as torch tensors): ``row`` (file row),
    ``trajectory`` (T, 7), ``target_pose`` (7,) = FK(last config) as xyz + wxyz (upstream's training
    target), the Primitives fields (PRIMITIVE_FIELDS; padding / zero-volume masked, zero quaternions →
    (1, 0, 0, 0)), and with raft_gym extras ``q_start``, ``goal_pose``, ``seed``, ``planning_time``,
    ``scene_type`` / ``problem_type`` / ``expert`` (names in items, int codes in batches; ``labels``
    decodes) and ``problem_json`` (items only).
    """

    def __init__(self, path: str | os.PathLike, expert: str = "global", block_rows: int = 4096):
        if expert not in EXPERT_KEYS:
            raise ValueError(f"expert must be one of {sorted(EXPERT_KEYS)}, got {expert!r}")
        self.path, self.expert, self.key = os.fspath(path), expert, EXPERT_KEYS[expert]
        with _open(self.path) as f:
            self.layout = _inspect(f, self.path, need=self.key)
            self.rows = np.flatnonzero(_scan(f, self.path, self.key, block_rows))
            self.attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        self.labels = self.layout.labels
        self._file, self._pid, self._handles = None, None, {}

    # ------------------------------------------------------------------ file handle
    def _datasets(self) -> dict[str, h5py.Dataset]:
        """This process's handles on the keys an item reads (the file opened on first use per process)."""
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = _open(self.path), os.getpid()
            keys = [self.key, *CUBOID_KEYS, *(CYLINDER_KEYS if self.layout.has_cylinders else ())]
            keys += [f"{EXTRAS}/{k}" for k in EXTRA_SPECS] if self.layout.has_extras else []
            self._handles = {k.split("/")[-1]: (self._file[k].asstr() if k.endswith("problem_json") else self._file[k])
                             for k in keys}
        return self._handles

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file, self._handles = None, {}

    def __getstate__(self):
        return {**self.__dict__, "_file": None, "_pid": None, "_handles": {}}

    def __enter__(self) -> "DatasetReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self.rows)

    def _indices(self, indices) -> np.ndarray:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if ((idx < -len(self)) | (idx >= len(self))).any():
            raise IndexError(f"{self.path}: index out of range for {len(self)} items")
        return self.rows[idx]

    def _read(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Raw arrays of file ``rows`` (any order): one contiguous read when they are dense, else a
        sorted point selection."""
        uniq, inv = np.unique(rows, return_inverse=True)
        lo, hi = (int(uniq[0]), int(uniq[-1]) + 1) if len(uniq) else (0, 0)
        out = {}
        for key, ds in self._datasets().items():
            try:
                x = ds[lo:hi][uniq - lo] if hi - lo <= 4 * len(uniq) else ds[uniq]
            except OSError as e:
                raise ValueError(f"{self.path}: key {key!r}: rows unreadable ({e})") from None
            out[key] = x[inv]
        return out

    def _assemble(self, raw: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, np.ndarray]:
        n = len(rows)
        if self.layout.has_cylinders:
            yc, yr, yh, yq = (raw[k] for k in CYLINDER_KEYS)
        else:  # upstream: one zero dummy cylinder
            yc, yr, yh, yq = np.zeros((n, 1, 3)), np.zeros((n, 1, 1)), np.zeros((n, 1, 1)), np.zeros((n, 1, 4))
        cq, c_real = _fix_quats(raw["cuboid_quaternions"])
        yq, y_real = _fix_quats(yq)
        traj = raw[self.key]
        last = fk(torch.as_tensor(traj[:, -1], dtype=torch.float64)).numpy()
        xyzw = Rotation.from_matrix(last[:, :3, :3]).as_quat()
        quat = np.roll(xyzw, 1, axis=-1) * np.where(xyzw[:, 3:] < 0, -1.0, 1.0)
        out = {"row": rows, "trajectory": traj, "target_pose": np.concatenate([last[:, :3, 3], quat], axis=-1),
               "cuboid_centers": raw["cuboid_centers"], "cuboid_dims": raw["cuboid_dims"], "cuboid_quats": cq,
               "cuboid_mask": c_real & (raw["cuboid_dims"] > 0).all(-1), "cylinder_centers": yc,
               "cylinder_radii": yr[..., 0], "cylinder_heights": yh[..., 0], "cylinder_quats": yq,
               "cylinder_mask": y_real & (yr[..., 0] > 0) & (yh[..., 0] > 0)}
        if self.layout.has_extras:
            out.update({k: raw[k] for k in EXTRA_SPECS})
        return out

    def __getitem__(self, i: int) -> dict:
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"index must be an int, got {type(i).__name__}; use get_batch for several")
        return self._item(self._assemble_rows(self._indices(i)), 0)

    def _assemble_rows(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        return self._assemble(self._read(rows), rows)

    def _item(self, block: dict[str, np.ndarray], j: int) -> dict:
        item = {k: v[j] for k, v in block.items()}
        for name, labels in self.labels.items():
            item[name] = labels[int(item[name])]
        return item

    def __iter__(self) -> Iterator[dict]:
        for lo in range(0, len(self), 256):
            block = self._assemble_rows(self.rows[lo:lo + 256])
            for j in range(len(block["row"])):
                yield self._item(block, j)

    def get_batch(self, indices, device=None, dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
        """Items ``indices`` stacked as tensors (floats in ``dtype``, masks bool, codes / seeds / rows int64)."""
        block = self._assemble_rows(self._indices(indices))
        block.pop("problem_json", None)
        out = {}
        for k, v in block.items():
            t = torch.as_tensor(np.ascontiguousarray(v))
            out[k] = t.to(device=device, dtype=dtype if t.is_floating_point() else
                          (torch.bool if t.dtype == torch.bool else torch.int64))
        return out

    def primitives(self, i: int, dtype: torch.dtype = torch.float32, device="cpu") -> Primitives:
        """The scene of item ``i`` as a single-scene Primitives (ValueError naming the file on bad values)."""
        item = self[i]
        try:
            return Primitives(**{k: torch.as_tensor(item[k]) for k in PRIMITIVE_FIELDS}).to(device, dtype)
        except ValueError as e:
            raise ValueError(f"{self.path}: row {item['row']}: {e}") from None

    def problem(self, i: int) -> PlanningProblem:
        """The stored PlanningProblem of item ``i`` (exact replay); ValueError if none was stored."""
        text = self[i].get("problem_json", "")
        if not text:
            raise ValueError(f"{self.path}: item {i} has no stored problem_json")
        return PlanningProblem.from_dict(json.loads(text))


# ---------------------------------------------------------------------------------------------- merging
def merge(shard_paths: Sequence[str | os.PathLike], out_path: str | os.PathLike, block_rows: int = 4096,
          **writer_kwargs) -> str:
    """Concatenate raft_gym shards (all rows, hybrid zeros kept) into ``out_path`` atomically, padding C / Y
    to the widest shard and re-coding labels; returns ``out_path``."""
    if not shard_paths:
        raise ValueError("merge needs at least one shard")
    paths = [os.fspath(p) for p in shard_paths]
    layouts = []
    for p in paths:
        with _open(p) as f:
            layouts.append(_inspect(f, p, need=None))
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
