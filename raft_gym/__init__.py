"""raft-gym: the world of the NeurRAFT benchmark (robot, scenes, geometry, experts, verifier, envs).

Nothing in this package learns; learning code lives in ``agents``.
"""
__version__ = "0.1.0"

from raft_gym import envs  # noqa: F401,E402  (registers RaftGym/FrankaPlanning-v0)
