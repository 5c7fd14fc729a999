"""Physics: the pybullet verifier of trajectories (collision meshes, MπNets success rule)."""
from raft_gym.sim.verdicts import TrajectoryCheck  # noqa: F401
from raft_gym.sim.verifier import BulletVerifier, orientation_error_deg, primitive_sdf  # noqa: F401
