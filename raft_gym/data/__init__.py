"""Datasets: demonstration files in MπNets' HDF5 layout with raft_gym's extras (``raft_gym.data.hdf5``)."""
from raft_gym.data.hdf5 import (  # noqa: F401
    EXPERT_KEYS, FORMAT_NAME, FORMAT_VERSION, PRIMITIVE_FIELDS, SEQUENCE_LENGTH, DatasetReader, DatasetWriter,
    DemoRecord, Layout, merge, write_shard,
)
