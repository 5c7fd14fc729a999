"""Planning problems of the MπNets benchmark: the :class:`PlanningProblem` type and its JSON files
(:mod:`raft_gym.problems.problem`), and the sampler (:mod:`raft_gym.problems.sampling`, its goal-pose draws in
:mod:`raft_gym.problems.poses`)."""
from raft_gym.problems.problem import (  # noqa: F401
    FORMAT_NAME, FORMAT_VERSION, PROBLEM_TYPES, TARGET_CUBE, PlanningProblem, load_problems, matrix_to_quat,
    save_problems,
)
from raft_gym.problems.sampling import sample_problem, sample_problems  # noqa: F401

__all__ = ["PROBLEM_TYPES", "FORMAT_NAME", "FORMAT_VERSION", "TARGET_CUBE", "PlanningProblem", "sample_problem",
           "sample_problems", "save_problems", "load_problems", "matrix_to_quat"]
