"""Scenes: primitives (single and batched), the MπNets scene generators, a scene and the Franka in a pybullet
world (:mod:`raft_gym.scene.bullet_world`), the simulated depth camera (:mod:`raft_gym.scene.camera`) and the
observation point clouds (:mod:`raft_gym.scene.pointcloud`)."""
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives, quat_to_matrix  # noqa: F401
from raft_gym.scene.scenes import SCENE_TYPES, Scene, generate_scene  # noqa: F401
