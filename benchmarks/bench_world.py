"""Speed of the benchmark world: scenes and problems sampled per second per family, verifier configs/s.

    .venv/bin/python benchmarks/bench_world.py [--problems 10] [--threads 1] [--json out.json]

Problems: `sample_problem(family, problem_type, seed)` for seeds 0..n-1 of every (family, type), wall time
per problem (scene draw, pose sampling, collision-free IK, pybullet confirmation). Verifier: pybullet
contact checks (scene + filtered self collision) of a 50-waypoint trajectory on each family's first scene.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from raft_gym.problems import PROBLEM_TYPES, sample_problem
from raft_gym.scene.scenes import SCENE_TYPES, generate_scene
from raft_gym.sim.verifier import BulletVerifier


def time_scenes(num: int) -> dict[str, float]:
    out = {}
    for family in SCENE_TYPES:
        t0 = time.perf_counter()
        for seed in range(num):
            generate_scene(family, seed)
        out[family] = num / (time.perf_counter() - t0)
    return out


def time_problems(num: int) -> dict[str, dict[str, float]]:
    sample_problem("tabletop", "task_oriented", 10_000)  # warm-up: URDF, sphere model, pybullet client
    out = {}
    for family in SCENE_TYPES:
        out[family] = {}
        for problem_type in PROBLEM_TYPES:
            t0 = time.perf_counter()
            for seed in range(num):
                sample_problem(family, problem_type, seed)
            out[family][problem_type] = num / (time.perf_counter() - t0)
    return out


def time_verifier(num_trajectories: int) -> dict[str, float]:
    out = {}
    rng = np.random.default_rng(0)
    with BulletVerifier() as verifier:
        for family in SCENE_TYPES:
            problem = sample_problem(family, "task_oriented", 0)
            verifier.set_scene(problem.obstacles)
            alphas = np.linspace(0, 1, 50)[:, None]
            trajs = [problem.q_start + alphas * (problem.q_goal - problem.q_start) + rng.normal(0, 0.05, (50, 7))
                     for _ in range(num_trajectories)]
            t0 = time.perf_counter()
            for traj in trajs:
                verifier.check_trajectory(traj)
            out[family] = 50 * num_trajectories / (time.perf_counter() - t0)
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", type=int, default=10, help="problems per (family, type)")
    parser.add_argument("--scenes", type=int, default=200, help="scenes per family")
    parser.add_argument("--trajectories", type=int, default=40, help="verifier trajectories per family")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    results = {"scenes_per_s": time_scenes(args.scenes), "problems_per_s": time_problems(args.problems),
               "verifier_configs_per_s": time_verifier(args.trajectories), "threads": args.threads}
    print("| family | scenes/s | " + " | ".join(f"{t} problems/s" for t in PROBLEM_TYPES) + " | verifier configs/s |")
    print("|---" * (3 + len(PROBLEM_TYPES)) + "|")
    for family in SCENE_TYPES:
        cells = [f"{results['scenes_per_s'][family]:,.0f}"]
        cells += [f"{results['problems_per_s'][family][t]:.2f}" for t in PROBLEM_TYPES]
        cells.append(f"{results['verifier_configs_per_s'][family]:,.0f}")
        print(f"| {family} | " + " | ".join(cells) + " |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
    return results


if __name__ == "__main__":
    main()
