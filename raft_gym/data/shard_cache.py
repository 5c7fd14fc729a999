"""A local cache of what a compact shard's rows rebuild, so that a training job loads 100k demos in seconds.

A compact shard (:mod:`raft_gym.data.compact`) stores a demo as the seeds that rebuild its scene and the vertices
that rebuild its global path; rebuilding costs ≈ 12 ms of CPU a row (retiming ≈ 8 ms, the scene ≈ 3 ms), about
20 minutes for 100,000 rows — at every start of every job that reads them. :func:`open_shard` keeps a shard's
rebuilt rows (:meth:`CompactShard.rebuilt`) in ``<cache dir>/compact-v1/<sha256 of the shard file>.npz`` (plain
arrays, read with ``allow_pickle=False``) and hands them back with :meth:`CompactShard.restore`, which checks every
row against the shard's own checks: a cache file can make a load faster, never different. An unreadable, foreign
or mismatching file is rebuilt and replaced; a cache that cannot be written is skipped with a warning.

Cache directory: ``$RAFT_GYM_CACHE``, else ``$XDG_CACHE_HOME/raft_gym``, else ``~/.cache/raft_gym``;
``RAFT_GYM_CACHE=off`` rebuilds every time. About 3 MB per 1,000 rows (the sparse paths in float64, which the
checks are of).
"""
from __future__ import annotations

import io
import os
import warnings
import zipfile
from pathlib import Path

import numpy as np

from raft_gym.data.compact import CompactShard
from raft_gym.files import sha256_file, write_atomic

__all__ = ["CACHE_ENV", "cache_dir", "open_shard"]

CACHE_ENV = "RAFT_GYM_CACHE"
CACHE_LAYOUT = "compact-v1"  # a new layout of the cached arrays needs a new name


def cache_dir() -> Path | None:
    """The cache directory of the module docstring; None when ``$RAFT_GYM_CACHE`` is ``off``."""
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() == "off" else Path(value).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "raft_gym"


def open_shard(path: str | os.PathLike) -> CompactShard:
    """``CompactShard(path)`` with its rebuilt rows from the cache (rebuilt and cached on a miss)."""
    shard, root = CompactShard(path), cache_dir()
    if root is None or not (len(shard.rebuilt_rows) or shard.columns["global_sparse"].any()):
        return shard
    file = root / CACHE_LAYOUT / f"{sha256_file(path)}.npz"
    try:
        with np.load(file, allow_pickle=False) as z:
            shard.restore({k: z[k] for k in z.files})
        return shard
    except FileNotFoundError:
        pass
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        pass  # unreadable or not this shard's: rebuilt below
    buffer = io.BytesIO()
    np.savez(buffer, **shard.rebuilt())
    try:
        write_atomic(file, buffer.getvalue())
    except OSError as e:
        warnings.warn(f"shard cache not written ({file}: {e}); set {CACHE_ENV}=off to skip it", stacklevel=2)
    return shard
