"""Fixtures shared by the env tests: each test module names its cheap problems in ``PROBLEM_SEEDS``
((scene_type, problem_type, seed) triples); they are sampled once per module and saved as a split file."""
import pytest

from raft_gym.problems import sample_problem, save_problems


@pytest.fixture(scope="module")
def problems(request):
    return [sample_problem(*args) for args in request.module.PROBLEM_SEEDS]


@pytest.fixture(scope="module")
def problems_file(problems, tmp_path_factory):
    path = tmp_path_factory.mktemp("split") / "problems.json"
    save_problems(path, problems)
    return path
