"""Tiny synthetic demo shards for the data-path tests (validity of the demos does not matter there)."""
import numpy as np
import torch

from raft_gym.data import DemoRecord
from raft_gym.problems import PROBLEM_TYPES
from raft_gym.robot import JOINT_LIMITS, fk
from raft_gym.scene.scenes import generate_scene

LO, HI = JOINT_LIMITS[:, 0].numpy(), JOINT_LIMITS[:, 1].numpy()


def demo_records(scene_type: str, seeds, rng: np.random.Generator) -> list[DemoRecord]:
    """Scenes of ``scene_type`` with paths a + s²(b − a): a non-uniform speed, so arc length ≠ sample index."""
    out = []
    for seed in seeds:
        a, b = rng.uniform(LO * 0.8, HI * 0.8), rng.uniform(LO * 0.8, HI * 0.8)
        traj = a + np.linspace(0, 1, 50)[:, None] ** 2 * (b - a)
        out.append(DemoRecord(global_solution=traj, obstacles=generate_scene(scene_type, seed).obstacles,
                              scene_type=scene_type, problem_type=str(rng.choice(PROBLEM_TYPES[:3])), seed=seed,
                              q_start=traj[0], goal_pose=fk(torch.as_tensor(traj[-1])).numpy(),
                              expert="rrtconnect", planning_time=0.1))
    return out
