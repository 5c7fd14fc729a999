"""Worker processes of the data jobs (``raft-gym generate``, ``raft-gym make-split``): a spawn pool whose
workers run torch on one thread, and the same one-thread scope for work done in this process."""
from __future__ import annotations

import multiprocessing as mp
import os
from contextlib import contextmanager

import torch

__all__ = ["worker_pool", "one_torch_thread"]


@contextmanager
def worker_pool(workers: int, initializer, initargs=()):
    """A spawn-context Pool of ``workers`` processes started with OMP_NUM_THREADS=1 and passive OpenMP
    waiting (torch in a child reads them at import; spinning OpenMP threads slow shared cores down)."""
    saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    os.environ.update(OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    try:
        pool = mp.get_context("spawn").Pool(workers, initializer=initializer, initargs=initargs)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    with pool:
        yield pool


@contextmanager
def one_torch_thread():
    """Torch on one thread in this process for the block (the workers of a pool start with one)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
