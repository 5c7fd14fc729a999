"""Sample the Panda's fixed surface points once and save them (raft_gym/robot/data/robot_surface_points.npz).

    python scripts/sample_robot_points.py [--seed 0] [--num-points 4096] [--out PATH]

See raft_gym.robot.points for the method (visual meshes, ∝ oriented-bounding-box area, link frames).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from raft_gym.robot.points import DATA_PATH, sample_surface_points


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="numpy seed of the surface sampling")
    parser.add_argument("--num-points", type=int, default=4096, help="robot points in total (all links)")
    parser.add_argument("--out", type=Path, default=DATA_PATH, help="output .npz")
    args = parser.parse_args(argv)
    data = sample_surface_points(args.num_points, args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **data)
    for name, count in zip(data["link_names"], data["counts"]):
        print(f"{name:20s} {count:5d}")
    print(f"{len(data['points'])} robot points, {len(data['gripper_points'])} gripper points -> {args.out} "
          f"({args.out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
