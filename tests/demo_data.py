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


def demo_problem(scene_type: str, seed: int, rng: np.random.Generator):
    """A PlanningProblem on ``generate_scene(scene_type, seed)`` with random start / goal (no validity), a
    cylinder and a zero-volume board among its obstacles, a target and a negative volume."""
    from raft_gym.problems import PlanningProblem
    from raft_gym.scene.primitives import Cuboid, Cylinder

    a, b = rng.uniform(LO * 0.8, HI * 0.8), rng.uniform(LO * 0.8, HI * 0.8)
    goal = fk(torch.as_tensor(b)).numpy()
    obstacles = [*generate_scene(scene_type, seed).obstacles, Cylinder([0.5, 0.1, 0.2], 0.04, 0.2, [0.9, 0.1, 0, 0]),
                 Cuboid([0.4, -0.3, 0.3], [0.3, 0.0, 0.2])]
    return PlanningProblem(scene_type=scene_type, problem_type=str(rng.choice(PROBLEM_TYPES)), seed=2**62 + seed,
                           obstacles=obstacles, q_start=a, goal_pose=goal,
                           target_volume=Cuboid(goal[:3, 3], [0.05, 0.05, 0.05]),
                           negative_volumes=[Cylinder(goal[:3, 3] + 0.3, 0.1, 0.1)], q_goal=b)


def smooth_path(a, b, rng: np.random.Generator) -> np.ndarray:
    """(50, 7) from a to b with a random smooth bend."""
    s = np.linspace(0, 1, 50)[:, None]
    return a + s * (b - a) + np.sin(np.pi * s) * rng.normal(0, 0.3, 7)
