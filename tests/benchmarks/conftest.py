"""The benchmark scripts are not a package: each test module loads its script by path through ``bench``."""
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def load_benchmark(name: str):
    """benchmarks/<name>.py as a module (registered in sys.modules so dataclasses / pickling resolve it)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bench(request):
    """The script named by the test module: tests/benchmarks/test_<name>.py → benchmarks/<name>.py."""
    return load_benchmark(Path(request.module.__file__).stem.removeprefix("test_"))
