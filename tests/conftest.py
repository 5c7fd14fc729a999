"""Test-wide settings.

Torch runs on one thread in tests: on a shared 2-core machine its OpenMP workers spin-wait for each other
and small kernels run 10–50× slower with two threads (measured; see raft_gym/geometry/sdf.py). The
environment variable must be set before torch is first imported, which pytest does after this file.
"""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

torch.set_num_threads(1)
