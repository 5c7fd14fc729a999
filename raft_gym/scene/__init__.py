"""Scenes: primitives (single and batched), and later the MπNets scene generators and point clouds."""
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives, quat_to_matrix  # noqa: F401
from raft_gym.scene.scenes import SCENE_TYPES, Scene, generate_scene  # noqa: F401
