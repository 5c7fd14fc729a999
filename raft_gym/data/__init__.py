"""Datasets: demonstration files in MπNets' HDF5 layout with raft_gym's extras (reading ``raft_gym.data.hdf5``, writing
``raft_gym.data.hdf5_write``), their sharded generation (``raft_gym.data.generate``) as compact shards
(``raft_gym.data.compact``) forming versioned demo sets (``raft_gym.data.demo_set``: checksums, HDF5 export,
regeneration; ``raft_gym.data.leakage``: no test problem in them) and the frozen benchmark splits (reading:
``raft_gym.data.splits``; building: ``raft_gym.data.split_build``).

The names below load their module on first use, so that importing one submodule (an env reading a bundled
split, say) does not import the generators and the experts.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    **{name: "raft_gym.data.hdf5" for name in ("EXPERT_KEYS", "FORMAT_NAME", "FORMAT_VERSION", "PRIMITIVE_FIELDS",
                                               "SEQUENCE_LENGTH", "DatasetReader", "Layout")},
    **{name: "raft_gym.data.hdf5_write" for name in ("DatasetWriter", "DemoRecord", "merge", "write_shard")},
    "GenerateConfig": "raft_gym.data.generate", "CompactShard": "raft_gym.data.compact",
    **{name: "raft_gym.data.demo_set" for name in ("merge_run", "regenerate_shard", "verified_shards")},
    "check_disjoint": "raft_gym.data.leakage",
    "available_splits": "raft_gym.data.splits", "load_split": "raft_gym.data.splits",
    "build_split": "raft_gym.data.split_build", "make_split": "raft_gym.data.split_build",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
