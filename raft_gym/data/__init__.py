"""Datasets: demonstration files in MπNets' HDF5 layout with raft_gym's extras (``raft_gym.data.hdf5``), their
sharded generation (``raft_gym.data.generate``) and the frozen benchmark splits (``raft_gym.data.splits``)."""
from raft_gym.data.hdf5 import (  # noqa: F401
    EXPERT_KEYS, FORMAT_NAME, FORMAT_VERSION, PRIMITIVE_FIELDS, SEQUENCE_LENGTH, DatasetReader, DatasetWriter,
    DemoRecord, Layout, merge, write_shard,
)
from raft_gym.data.generate import GenerateConfig, generate, merge_run  # noqa: F401,E402
from raft_gym.data.splits import available_splits, build_split, load_split, make_split  # noqa: F401,E402
