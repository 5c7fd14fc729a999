"""Test-wide settings and the ``script`` fixture.

Torch runs on one thread in tests: on a shared 2-core machine its OpenMP workers spin-wait for each other
and small kernels run 10–50× slower with two threads (measured; see raft_gym/geometry/sdf.py). The
environment variable must be set before torch is first imported, which pytest does after this file. The shard
cache (raft_gym.data.shard_cache) is a fresh directory per test session, never the user's.
"""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import atexit  # noqa: E402
import importlib.util  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]

# the shard cache (raft_gym.data.shard_cache) of this test session: its own, removed at exit (scripts the tests
# run inherit it)
os.environ["RAFT_GYM_CACHE"] = tempfile.mkdtemp(prefix="raft_gym_cache_")
atexit.register(shutil.rmtree, os.environ["RAFT_GYM_CACHE"], ignore_errors=True)


@pytest.fixture(scope="module")
def script(request):
    """The script a test module is named after, loaded by path (benchmarks/ and scripts/ are not packages):
    tests/<folder>/test_<name>.py → <folder>/<name>.py, registered in sys.modules so dataclasses and pickling
    resolve it."""
    test = Path(request.module.__file__)
    name = test.stem.removeprefix("test_")
    spec = importlib.util.spec_from_file_location(name, ROOT / test.parent.name / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
