"""The Franka Panda: kinematics, collision spheres, surface points and inverse kinematics."""
from raft_gym.robot.franka import (  # noqa: F401
    ACCELERATION_LIMITS, ARM_LINK_NAMES, FINGER_OPENING, JERK_LIMITS, JOINT_LIMITS, JOINT_NAMES, LINK_NAMES,
    NEUTRAL, PUBLISHED_JOINT_LIMITS, RIGHT_GRIPPER_FROM_LINK8, URDF_PATH, VELOCITY_LIMITS, check_q, fk, jacobian,
    link_poses, normalize_joints, unnormalize_joints, within_limits,
)
from raft_gym.robot.ik import IKResult, solve_ik  # noqa: E402,F401
from raft_gym.robot.points import RobotPointSampler  # noqa: E402,F401
