"""Experts that make demonstrations: the global expert (OMPL in joint space) and time parametrisation."""
from raft_gym.experts.global_expert import (
    PLANNERS, BatchedMotionValidator, ConfigChecker, ExpertResult, GlobalExpert,
)
from raft_gym.experts.timing import TimedPath, drop_redundant, retime, time_parametrize

__all__ = ["PLANNERS", "BatchedMotionValidator", "ConfigChecker", "ExpertResult", "GlobalExpert", "TimedPath",
           "drop_redundant", "retime", "time_parametrize"]
