"""``raft-gym demo``: what the foundation does, on one tabletop scene, printed as tables.

1. A tabletop task-oriented problem sampled from a seed (scene, collision-free start, goal pose).
2. Multi-solution IK for the goal pose, filtered by the sphere model (scene + self collision), sorted by
   joint distance to the start.
3. A straight joint-space anchor sequence (8 anchors) from the start to each of the three closest IK goals,
   reconstructed by the cubic spline into 50 waypoints, scored by the sphere-model clearance ``d_min`` and
   checked by the pybullet verifier against the robot's meshes.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from raft_gym.geometry.clearance import config_clearance, min_clearance, scene_collision
from raft_gym.geometry.spline import interpolate
from raft_gym.problems import sample_problem
from raft_gym.robot.ik import solve_ik
from raft_gym.robot.spheres import self_collision
from raft_gym.sim.verifier import BulletVerifier


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, rows)])


def run_demo(seed: int = 0, device: str = "cpu") -> str:
    dtype = torch.float64
    problem = sample_problem("tabletop", "task_oriented", seed)
    prims = problem.primitives(dtype=dtype, device=device)
    q_start = torch.as_tensor(problem.q_start, dtype=dtype, device=device)
    target = torch.as_tensor(problem.goal_pose, dtype=dtype, device=device)

    t0 = time.perf_counter()
    in_collision = lambda q: scene_collision(q, prims) | self_collision(q)  # noqa: E731 (sphere model)
    ik = solve_ik(target, num_solutions=8, reference=q_start, collision_fn=in_collision, seed=seed)
    ik_ms = 1e3 * (time.perf_counter() - t0)
    sols = ik.q[ik.valid]
    out = [f"Problem: tabletop task_oriented (seed {seed}), {len(problem.obstacles)} obstacles. "
           f"Goal right_gripper position {np.round(target[:3, 3].cpu().numpy(), 3).tolist()} m.",
           "", f"IK: {len(sols)} distinct collision-free solutions (sphere model) in {ik_ms:.1f} ms, "
           "sorted by joint distance to q_start", ""]
    rows = []
    for k in range(len(sols)):
        rows.append([str(k), " ".join(f"{v:+.2f}" for v in sols[k].tolist()),
                     f"{(sols[k] - q_start).norm():.2f}", f"{1e3 * ik.position_error[ik.valid][k]:.3f}",
                     f"{ik.orientation_error_deg[ik.valid][k]:.3f}",
                     f"{config_clearance(sols[k], prims).item() * 100:+.1f}"])
    out.append(_table(["#", "q (rad)", "|q − q_start|", "pos err (mm)", "ori err (°)", "clearance (cm)"], rows))

    n = min(3, len(sols))
    alphas = torch.linspace(0, 1, 8, dtype=dtype, device=device)[:, None]
    anchors = torch.stack([q_start + alphas * (sols[k] - q_start) for k in range(n)])  # (n, 8, 7)
    traj = interpolate(anchors, 50)
    d_min = min_clearance(traj, prims)
    rows = []
    with BulletVerifier() as verifier:
        verifier.set_scene(problem.obstacles)
        for k in range(n):
            rep = verifier.evaluate(traj[k].cpu().numpy(), target.cpu().numpy(), problem.target_volume,
                                    problem.negative_volumes)
            rows.append([f"start → IK #{k}", f"{d_min[k].item() * 100:+.1f}", str(bool(rep["collision"])),
                         str(bool(rep["self_collision"])), f"{rep['position_error'] * 100:.2f}",
                         f"{rep['ee_path_length']:.2f}", str(bool(rep["success"]))])
    out += ["", "Straight-line anchors (8) → cubic spline (50 waypoints), scored against the scene", "",
            _table(["trajectory", "d_min spheres (cm)", "bullet collision", "self collision", "pos err (cm)",
                    "EE path (m)", "MπNets success"], rows)]
    return "\n".join(out)
