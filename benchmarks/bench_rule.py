"""Cost of MπNets' validity rule per 50-waypoint trajectory, and the share of each check.

    .venv/bin/python benchmarks/bench_rule.py [--trajectories 40] [--threads 1] [--json out.json]

Per scene family: the first task-oriented problem's scene and 50-waypoint trajectories (the straight joint-space
line start → goal plus N(0, 0.05 rad) noise per waypoint, so some waypoints collide). Timed, per trajectory:

* ``rule`` — :meth:`BulletVerifier.check_trajectory` (every waypoint, every term: what ``evaluate`` pays);
* ``early exit`` — :meth:`BulletVerifier.all_valid` (stops at the first violation: the candidate filter);
* ``dense`` — :meth:`BulletVerifier.check_trajectory` with ``resolution=DENSE_RESOLUTION`` (waypoints + segments);
* the checks alone, on all 50 waypoints: published limits, MπNets' 56 self spheres (one batched pass), the
  low-detail bullet Franka, the high-detail one. Their share is of their sum; the rule itself calls the
  high-detail model only where it can change the verdict (the ``HD calls`` column: fraction of waypoints).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from raft_gym.problems import sample_problem
from raft_gym.robot import URDF_PATH, within_limits
from raft_gym.robot.hd_model import require_hd_model
from raft_gym.robot.spheres import self_collision
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.scene.bullet_world import BulletWorld
from raft_gym.sim.verifier import DENSE_RESOLUTION, BulletVerifier

CHECKS = ("limits", "spheres", "low-detail", "high-detail")


def _per_trajectory_ms(fn, trajs) -> float:
    t0 = time.perf_counter()
    for traj in trajs:
        fn(traj)
    return 1e3 * (time.perf_counter() - t0) / len(trajs)


def time_family(family: str, num: int, verifier: BulletVerifier, low: BulletWorld, high: BulletWorld) -> dict:
    problem = sample_problem(family, "task_oriented", 0)
    rng = np.random.default_rng(0)
    alphas = np.linspace(0, 1, 50)[:, None]
    trajs = [problem.q_start + alphas * (problem.q_goal - problem.q_start) + rng.normal(0, 0.05, (50, 7))
             for _ in range(num)]
    for world in (verifier, low, high):
        world.set_scene(problem.obstacles)
    checks = {
        "limits": lambda t: within_limits(torch.as_tensor(t)),
        "spheres": lambda t: self_collision(torch.as_tensor(t)),
        "low-detail": lambda t: [low.contacts(x) for x in t],
        "high-detail": lambda t: [high.contacts(x) for x in t],
    }
    parts = {name: _per_trajectory_ms(fn, trajs) for name, fn in checks.items()}
    low_hit = np.array([[low.contacts(x)[1] for x in t] for t in trajs])
    spheres = np.array([self_collision(torch.as_tensor(t)).numpy() for t in trajs])
    flags = [verifier.check_trajectory(t) for t in trajs]
    return {
        "rule_ms": _per_trajectory_ms(verifier.check_trajectory, trajs),
        "early_exit_ms": _per_trajectory_ms(verifier.all_valid, trajs),
        "dense_ms": _per_trajectory_ms(lambda t: verifier.check_trajectory(t, DENSE_RESOLUTION), trajs),
        "parts_ms": parts,
        "shares": {name: ms / sum(parts.values()) for name, ms in parts.items()},
        "hd_call_fraction": float((low_hit | ~spheres).mean()),
        "violating_trajectories": float(np.mean([f.physical_violation for f in flags])),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trajectories", type=int, default=40, help="trajectories per family")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    with BulletVerifier() as verifier:
        low, high = BulletWorld(URDF_PATH), BulletWorld(require_hd_model())
        results = {family: time_family(family, args.trajectories, verifier, low, high) for family in SCENE_TYPES}
        low.close()
        high.close()
    print("| family | rule ms/traj | early exit ms | dense ms | " + " | ".join(f"{c} ms (share)" for c in CHECKS)
          + " | HD calls | violating |")
    print("|---" * (7 + len(CHECKS)) + "|")
    for family, r in results.items():
        cells = [f"{r['rule_ms']:.1f}", f"{r['early_exit_ms']:.1f}", f"{r['dense_ms']:.0f}"]
        cells += [f"{r['parts_ms'][c]:.2f} ({r['shares'][c]:.0%})" for c in CHECKS]
        cells += [f"{r['hd_call_fraction']:.0%}", f"{r['violating_trajectories']:.0%}"]
        print(f"| {family} | " + " | ".join(cells) + " |")
    out = {"families": results, "trajectories": args.trajectories, "threads": args.threads}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
