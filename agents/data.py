"""Pretraining data: demonstration shards → in-memory anchors + scenes, point clouds sampled on the fly in torch.

:class:`DemoDataset` reads every row of the given files once — ``raft-gym generate``'s compact shards
(:class:`raft_gym.data.compact.CompactShard`; a directory with a ``manifest.json`` is a demo set whose shards are
checked against their sha256 first, :func:`raft_gym.data.demo_set.verified_shards`) or HDF5 files in MπNets'
layout (users' MπNets files, older HDF5 shards; :class:`raft_gym.data.hdf5.DatasetReader`, in blocks) — and
keeps per row, as tensors on ``device`` (format 2 compact shards rebuild their scenes and global paths: ≈ 12 ms
of CPU a demo the first time, then from the local cache of :mod:`raft_gym.data.shard_cache`, docs/DATA.md):

- ``anchors`` (N, 7) float32: :func:`raft_gym.geometry.spline.subsample_arc_length` of the expert trajectory to
  N = ``num_anchors`` configurations at uniform joint-space arc length (computed in float64, then cast), so
  anchor 0 is the trajectory's first configuration and anchor N − 1 its last, exactly.
- ``q_start`` (7,) = anchors[0] (the configuration the robot points are drawn at; for generated demos the
  trajectory starts at the problem's stored ``q_start``).
- ``goal_pose`` (4, 4) = FK(anchors[N − 1]) at ``right_gripper``: the pose the demonstration reaches (upstream's
  training target), consistent with the clean goal anchor the model is conditioned on.
- the scene as padded :class:`~raft_gym.scene.primitives.Primitives` fields (padded across files to the widest),
  ``scene_type`` / ``problem_type`` as indices into ``SCENE_TYPES`` / ``PROBLEM_TYPES`` (−1 for MπNets files,
  which store neither).

:meth:`DemoDataset.batch` draws the observation clouds (B, P, 4) for a batch in one call of
:func:`raft_gym.scene.pointcloud.observation_points_batch` (robot at ``q_start`` label 0, obstacles label 1,
target gripper label 2 with ``target_points``), from the caller's ``torch.Generator``. Nothing is cached between
batches: every epoch sees fresh surface samples, as with upstream's on-the-fly sampler, but in batched torch
instead of per-sample numpy (``benchmarks/bench_data.py`` measures it).

Order. :class:`BatchSchedule` makes global step s a pure function of (seed, s): epoch e = s // steps_per_epoch
walks ``epoch_permutation(n, seed, e)`` in consecutive slices of ``batch_size`` (the incomplete tail is dropped),
and :func:`derive_seed` turns (seed, s, rank, stream) into the seeds of the step's generators. A run resumed at
step s therefore sees exactly the batches it would have seen without the interruption.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from raft_gym.data.compact import CompactShard, is_compact_shard
from raft_gym.data.demo_set import MANIFEST_NAME, verified_shards
from raft_gym.data.hdf5 import EXPERT_KEYS, PRIMITIVE_FIELDS, DatasetReader
from raft_gym.data.shard_cache import open_shard
from raft_gym.problems import PlanningProblem
from raft_gym.geometry.spline import subsample_arc_length
from raft_gym.problems import PROBLEM_TYPES
from raft_gym.robot import fk
from raft_gym.robot.points import RobotPointSampler
from raft_gym.scene.pointcloud import observation_points_batch
from raft_gym.scene.primitives import Primitives
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.validate import check_choice, check_int

__all__ = ["DemoDataset", "BatchSchedule", "resolve_paths", "derive_seed", "epoch_permutation"]

SHARD_GLOBS = ("shard_*.npz", "shard_*.h5")


def derive_seed(*keys: int) -> int:
    """A 63-bit seed from non-negative integer keys (numpy ``SeedSequence``: well mixed, platform independent)."""
    words = np.random.SeedSequence([int(k) for k in keys]).generate_state(2, np.uint32)
    return int((int(words[0]) << 31) ^ int(words[1]))


def epoch_permutation(num_items: int, seed: int, epoch: int) -> torch.Tensor:
    """(num_items,) int64 CPU permutation of epoch ``epoch`` of a run seeded ``seed``."""
    gen = torch.Generator().manual_seed(derive_seed(seed, epoch, 0x5EED))
    return torch.randperm(num_items, generator=gen)


class BatchSchedule:
    """Global batch ``batch_size`` of every step: step s reads slice s mod steps_per_epoch of epoch
    s // steps_per_epoch's permutation (tail dropped). The current epoch's permutation is cached."""

    def __init__(self, num_items: int, batch_size: int, seed: int):
        if batch_size < 1 or num_items < batch_size:
            raise ValueError(f"batch_size {batch_size} must be in [1, {num_items}] (the dataset size)")
        self.num_items, self.batch_size, self.seed = int(num_items), int(batch_size), int(seed)
        self.steps_per_epoch = self.num_items // self.batch_size
        self._epoch, self._perm = -1, None

    def epoch(self, step: int) -> int:
        return step // self.steps_per_epoch

    def indices(self, step: int) -> torch.Tensor:
        """(batch_size,) int64 CPU dataset indices of global step ``step`` (0-based)."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        e = self.epoch(step)
        if e != self._epoch:
            self._epoch, self._perm = e, epoch_permutation(self.num_items, self.seed, e)
        lo = (step % self.steps_per_epoch) * self.batch_size
        return self._perm[lo:lo + self.batch_size]


def resolve_paths(paths: Sequence[str | os.PathLike] | str | os.PathLike) -> list[Path]:
    """Files as given, directories expanded: a generate directory (``manifest.json``) to its finished shards,
    sha256 checked; any other to its sorted ``shard_*.npz`` then ``shard_*.h5``. ValueError naming a missing
    path, a directory without shards or a shard that fails its checksum."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            shards = verified_shards(p) if (p / MANIFEST_NAME).is_file() else \
                [f for pattern in SHARD_GLOBS for f in sorted(p.glob(pattern))]
            if not shards:
                raise ValueError(f"{p}: directory holds no {' or '.join(SHARD_GLOBS)} files")
            out += shards
        elif p.is_file():
            out.append(p)
        else:
            raise ValueError(f"{p}: no such file or directory")
    if not out:
        raise ValueError("no dataset paths given")
    return out


def _codes(block: dict, reader: DatasetReader, name: str, vocab: Sequence[str], n: int) -> torch.Tensor:
    """File codes of ``name`` → indices into ``vocab`` (−1 where the file stores no such column)."""
    if name not in block:
        return torch.full((n,), -1, dtype=torch.int64)
    table = torch.tensor([vocab.index(lab) if lab in vocab else -1 for lab in reader.labels[name]], dtype=torch.int64)
    return table[block[name]]


def _pad(x: torch.Tensor, width: int, fill: float | bool) -> torch.Tensor:
    """Pad dim 1 of ``x`` to ``width`` with ``fill`` (quaternion padding gets (1, 0, 0, 0))."""
    extra = width - x.shape[1]
    if extra == 0:
        return x
    pad = torch.full((x.shape[0], extra, *x.shape[2:]), fill, dtype=x.dtype)
    if x.ndim == 3 and x.shape[-1] == 4:
        pad[..., 0] = 1.0
    return torch.cat([x, pad], 1)


class DemoDataset:
    """All demonstrations of ``paths`` (files or directories of shards) with ``expert``'s trajectories — or the
    first ``limit`` of them in file order (nested subsets: a data-scaling study's sizes), the files past it not
    read — as in-memory tensors on ``device`` (module docstring). ``batch(indices, generator)`` → TensorDict;
    ``problem(index)`` the row's stored problem."""

    def __init__(self, paths, num_anchors: int = 8, expert: str = "global", num_robot_points: int = 2048,
                 num_obstacle_points: int = 4096, target_points: bool = False, num_target_points: int = 128,
                 device: torch.device | str = "cpu", block_rows: int = 4096, limit: int | None = None):
        check_choice("expert", expert, sorted(EXPERT_KEYS))
        if limit is not None:
            check_int("limit", limit, 1)
        for name, v, lo in (("num_anchors", num_anchors, 2), ("num_robot_points", num_robot_points, 1),
                            ("num_obstacle_points", num_obstacle_points, 1), ("num_target_points", num_target_points, 1),
                            ("block_rows", block_rows, 1)):
            check_int(name, v, lo)
        self.paths = resolve_paths(paths)
        self.expert, self.num_anchors = expert, int(num_anchors)
        self.num_robot_points, self.num_obstacle_points = int(num_robot_points), int(num_obstacle_points)
        self.target_points, self.num_target_points = bool(target_points), int(num_target_points)
        self.device = torch.device(device)
        parts, self.file_rows, self._rows = [], [], []
        left = np.iinfo(np.int64).max if limit is None else limit
        for k, path in enumerate(self.paths):
            if not left:
                self.paths = self.paths[:k]
                break
            if is_compact_shard(path):
                shard = open_shard(path)
                rows, trajectories = shard.paths(expert)
                rows, trajectories = rows[:left], trajectories[:left]
                self._rows.append(rows)
                self.file_rows.append(len(rows))
                if len(rows):
                    parts.append(self._load_compact(shard, rows, trajectories))
                left -= len(rows)
                continue
            with DatasetReader(path, expert=expert, block_rows=block_rows) as reader:
                n = int(min(len(reader), left))
                self.file_rows.append(n)
                self._rows.append(np.arange(n))
                for lo in range(0, n, block_rows):
                    parts.append(self._load_block(reader, np.arange(lo, min(lo + block_rows, n))))
                left -= n
        if not parts:
            raise ValueError(f"no {expert!r} demonstrations in {[str(p) for p in self.paths]}")
        widths = {"cuboid": max(p["cuboid_mask"].shape[1] for p in parts),
                  "cylinder": max(p["cylinder_mask"].shape[1] for p in parts)}
        data = {}
        for key in parts[0]:
            fill = False if key.endswith("mask") else 0.0
            vals = [_pad(p[key], widths[key.split("_")[0]], fill) if key in PRIMITIVE_FIELDS else p[key] for p in parts]
            data[key] = torch.cat(vals).to(self.device)
        self._data = data
        self._offsets = np.cumsum([0, *self.file_rows])
        self._open: tuple[int, CompactShard | None] = (-1, None)
        self.sampler = RobotPointSampler(self.device)

    def _anchors(self, trajectories: torch.Tensor) -> dict[str, torch.Tensor]:
        anchors = subsample_arc_length(trajectories, self.num_anchors)
        return {"anchors": anchors.float(), "q_start": anchors[:, 0].float(), "goal_pose": fk(anchors[:, -1]).float()}

    def _load_block(self, reader: DatasetReader, idx: np.ndarray) -> dict[str, torch.Tensor]:
        b = reader.get_batch(idx, dtype=torch.float64)
        out = {**self._anchors(b["trajectory"]), "scene_type": _codes(b, reader, "scene_type", SCENE_TYPES, len(idx)),
               "problem_type": _codes(b, reader, "problem_type", PROBLEM_TYPES, len(idx))}
        for key in PRIMITIVE_FIELDS:
            out[key] = b[key] if key.endswith("mask") else b[key].float()
        return out

    def _load_compact(self, shard: CompactShard, rows: np.ndarray, trajectories: np.ndarray) -> dict[str, torch.Tensor]:
        out = self._anchors(torch.from_numpy(trajectories).double())
        out.update({k: torch.from_numpy(shard.columns[k][rows].astype(np.int64)) for k in ("scene_type", "problem_type")})
        scene = shard.scene_columns(rows)
        for key in PRIMITIVE_FIELDS:
            out[key] = torch.from_numpy(scene[key]) if key.endswith("mask") else torch.from_numpy(scene[key]).float()
        return out

    def __len__(self) -> int:
        return self._data["anchors"].shape[0]

    def problem(self, index: int) -> PlanningProblem | None:
        """Row ``index``'s stored problem (compact shards: its geometry, start, goal and volumes as sampled; HDF5
        files: their ``problem_json``), None for files that store none (MπNets' own)."""
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"dataset index {index} out of range [0, {len(self)})")
        k = int(np.searchsorted(self._offsets, index, side="right") - 1)
        item = index - int(self._offsets[k])  # the file's item (HDF5: rows with this expert's path)
        if is_compact_shard(self.paths[k]):
            if self._open[0] != k:  # the last shard read stays open: consecutive indices read it once
                self._open = (k, CompactShard(self.paths[k]))
            return self._open[1].problem(int(self._rows[k][item]))
        with DatasetReader(self.paths[k], expert=self.expert) as reader:
            return reader.problem(item) if reader.layout.has_extras and reader[item]["problem_json"] else None

    @property
    def num_points(self) -> int:
        """P of every observation cloud."""
        return self.num_robot_points + self.num_obstacle_points + (self.num_target_points if self.target_points else 0)

    def primitives(self, indices: torch.Tensor) -> Primitives:
        """The scenes of ``indices`` (B,) as a batched Primitives (float32, on ``device``)."""
        return Primitives(**{k: self._data[k][indices] for k in PRIMITIVE_FIELDS})

    def _indices(self, indices) -> torch.Tensor:
        idx = torch.as_tensor(indices, dtype=torch.int64).reshape(-1)
        if idx.numel() == 0:
            raise ValueError("batch needs at least one index")
        if (idx < 0).any() or (idx >= len(self)).any():
            raise IndexError(f"batch indices must lie in [0, {len(self)}), got {idx.min().item()}..{idx.max().item()}")
        return idx.to(self.device)

    def batch(self, indices, generator: torch.Generator | None = None) -> TensorDict:
        """TensorDict (batch size B) of rows ``indices``: ``points`` (B, P, 4) float32 sampled now from
        ``generator``, ``anchors`` (B, N, 7), ``q_start`` (B, 7), ``goal_pose`` (B, 4, 4), ``scene_type`` /
        ``problem_type`` (B,) int64 and ``index`` (B,)."""
        idx = self._indices(indices)
        d = {k: self._data[k][idx] for k in ("anchors", "q_start", "goal_pose", "scene_type", "problem_type")}
        d["points"] = observation_points_batch(self.primitives(idx), d["q_start"], d["goal_pose"],
                                               num_robot=self.num_robot_points, num_obstacle=self.num_obstacle_points,
                                               num_target=self.num_target_points, target_points=self.target_points,
                                               generator=generator, sampler=self.sampler)
        d["index"] = idx
        return TensorDict(d, batch_size=[len(idx)], device=self.device)

    def __repr__(self) -> str:
        return (f"DemoDataset({len(self)} {self.expert!r} demos from {len(self.paths)} files, N={self.num_anchors}, "
                f"P={self.num_points}, device={self.device})")
