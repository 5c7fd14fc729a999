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

This module reads them (:class:`DatasetReader`); :mod:`raft_gym.data.hdf5_write` writes and merges them.
Writers write a temporary file beside ``path`` and rename it onto ``path`` on close
(:func:`raft_gym.files.atomic_path`), so a killed writer never leaves a partial file at ``path``. Readers validate on open and raise ValueError naming the file and the key;
they also read the original MπNets files (MπNets keys only; no cylinder keys ⇒ one zero dummy cylinder,
as upstream's loader).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Iterator

import h5py
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from raft_gym.problems import PROBLEM_TYPES, PlanningProblem
from raft_gym.robot import fk
from raft_gym.scene.primitives import Primitives
from raft_gym.scene.scenes import SCENE_TYPES

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "SEQUENCE_LENGTH", "EXPERT_KEYS", "PRIMITIVE_FIELDS", "EXTRAS",
           "CUBOID_KEYS", "CYLINDER_KEYS", "LABELLED", "EXTRA_SPECS", "Layout", "open_demo_file", "inspect_layout",
           "DatasetReader"]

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


def open_demo_file(path: str) -> h5py.File:
    """``path`` opened read-only; FileNotFoundError if absent, ValueError naming it if it is not HDF5."""
    if not os.path.exists(path):
        raise FileNotFoundError(path)
    try:
        return h5py.File(path, "r")
    except OSError as e:  # truncated or not HDF5
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from None



def inspect_layout(f: h5py.File, path: str, need: str | None) -> Layout:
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
        with open_demo_file(self.path) as f:
            self.layout = inspect_layout(f, self.path, need=self.key)
            self.rows = np.flatnonzero(_scan(f, self.path, self.key, block_rows))
            self.attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        self.labels = self.layout.labels
        self._file, self._pid, self._handles = None, None, {}

    # ------------------------------------------------------------------ file handle
    def _datasets(self) -> dict[str, h5py.Dataset]:
        """This process's handles on the keys an item reads (the file opened on first use per process)."""
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = open_demo_file(self.path), os.getpid()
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

