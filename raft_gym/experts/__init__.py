"""Experts that make demonstrations: the global expert (OMPL in joint space), the hybrid expert (task-space plan +
reactive controller, an open re-implementation of upstream's Lula-based one) and time parametrisation."""
from raft_gym.experts.fabric_controller import FabricController, TrackingResult
from raft_gym.experts.config_checker import ConfigChecker
from raft_gym.experts.global_expert import BatchedMotionValidator, ExpertResult, GlobalExpert
from raft_gym.experts.ompl_tools import PLANNERS
from raft_gym.experts.hybrid_expert import GripperChecker, HybridExpert, HybridResult, gripper_spheres
from raft_gym.experts.timing import TimedPath, drop_redundant, retime, time_parametrize

__all__ = ["PLANNERS", "BatchedMotionValidator", "ConfigChecker", "ExpertResult", "FabricController", "GlobalExpert",
           "GripperChecker", "HybridExpert", "HybridResult", "TimedPath", "TrackingResult", "drop_redundant",
           "gripper_spheres", "retime", "time_parametrize"]
