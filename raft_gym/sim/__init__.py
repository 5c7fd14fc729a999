"""Physics: the pybullet verifier of trajectories (collision meshes, MπNets success rule)."""
from raft_gym.sim.verifier import (  # noqa: F401
    BulletVerifier, TrajectoryCheck, orientation_error_deg, primitive_sdf, quat_wxyz_to_matrix,
)
