"""The benchmark scripts are not a package: each test module gets its script as ``bench``."""
import pytest


@pytest.fixture(scope="module")
def bench(script):
    """tests/benchmarks/test_<name>.py → benchmarks/<name>.py (the ``script`` fixture of tests/conftest.py)."""
    return script
