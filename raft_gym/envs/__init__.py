"""Gymnasium environments: ``RaftGym/FrankaPlanning-v0`` (:class:`PlanningEnv`) and its natively batched
:class:`PlanningVectorEnv` (``gymnasium.make_vec``'s default for this id).

Importing this package (``import raft_gym`` does) registers the id; the env modules themselves load on first
use, so registration stays cheap.
"""
from __future__ import annotations

import gymnasium

__all__ = ["ENV_ID", "PlanningEnv", "PlanningVectorEnv", "check_problem"]

ENV_ID = "RaftGym/FrankaPlanning-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="raft_gym.envs.planning_env:PlanningEnv",
                       vector_entry_point="raft_gym.envs.vector_env:PlanningVectorEnv")


def __getattr__(name: str):
    if name == "PlanningEnv":
        from raft_gym.envs.planning_env import PlanningEnv

        return PlanningEnv
    if name == "PlanningVectorEnv":
        from raft_gym.envs.vector_env import PlanningVectorEnv

        return PlanningVectorEnv
    if name == "check_problem":  # whether the env can pose a problem (inside its observation space)
        from raft_gym.envs.common import check_problem

        return check_problem
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
