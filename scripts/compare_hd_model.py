"""Contact agreement of our high-detail Franka with a reference high-detail URDF (e.g. MπNets' own).

MπNets' ``hd_panda.urdf`` ships inside robofin's PyPI wheel (``robofin/urdf/franka_panda/hd_panda.urdf``); it is
used here only as an oracle, never bundled. Each trial draws a configuration uniformly within the joint limits
and one box (sides 1–8 cm) centred near a random point of the robot's surface (offset N(0, 5 cm) per axis,
so that about half the trials touch), then asks every model for scene
penetration (spec §6.2 semantics, :class:`raft_gym.scene.bullet_world.BulletWorld`); self contacts are compared on
the same configurations. Prints agreement rates and the rule's verdict (LD AND HD) against the same rule with
the reference HD model.

    python scripts/compare_hd_model.py --reference /path/to/robofin/urdf/franka_panda/hd_panda.urdf --trials 2000
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from raft_gym.robot import JOINT_LIMITS, URDF_PATH
from raft_gym.robot.hd_model import require_hd_model
from raft_gym.robot.points import RobotPointSampler
from raft_gym.scene import Cuboid
from raft_gym.scene.bullet_world import BulletWorld


def trials(n: int, seed: int):
    """(q, box) pairs: uniform q, one box centred near a random surface point of link1..hand."""
    rng = np.random.default_rng(seed)
    sampler = RobotPointSampler()
    base = sampler.link_slices["panda_link0"]
    lo, hi = JOINT_LIMITS.numpy().T
    for _ in range(n):
        q = rng.uniform(lo, hi)
        points = np.delete(sampler.robot_points(torch.as_tensor(q), num_points=None).numpy(), base, axis=0)
        centre = points[rng.integers(len(points))] + rng.normal(0, 0.05, 3)
        quat = rng.normal(size=4)
        yield q, Cuboid(centre, rng.uniform(0.01, 0.08, 3), quat / np.linalg.norm(quat))


def compare(reference: Path, n: int, seed: int) -> dict:
    worlds = {"low": BulletWorld(URDF_PATH), "ours": BulletWorld(require_hd_model()), "ref": BulletWorld(reference)}
    scene, self_hit = {k: [] for k in worlds}, {k: [] for k in worlds}
    for q, box in trials(n, seed):
        for name, world in worlds.items():
            world.set_scene([box])
            _, hit, pairs = world.contacts(q)
            scene[name].append(hit)
            self_hit[name].append(bool(pairs))
    s = {k: np.array(v) for k, v in scene.items()}
    h = {k: np.array(v) for k, v in self_hit.items()}
    return {
        "trials": n,
        "scene contact rate": {k: float(v.mean()) for k, v in s.items()},
        "scene agreement ours vs ref": float((s["ours"] == s["ref"]).mean()),
        "scene agreement low vs ref": float((s["low"] == s["ref"]).mean()),
        "rule (low AND hd) agreement ours vs ref": float(((s["low"] & s["ours"]) == (s["low"] & s["ref"])).mean()),
        "self contact rate": {k: float(v.mean()) for k, v in h.items()},
        "self agreement ours vs ref": float((h["ours"] == h["ref"]).mean()),
        "ours-only scene contacts": int((s["ours"] & ~s["ref"]).sum()),
        "ref-only scene contacts": int((~s["ours"] & s["ref"]).sum()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=Path, required=True, help="reference hd_panda.urdf")
    parser.add_argument("--trials", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not args.reference.is_file():
        parser.error(f"no reference URDF at {args.reference}")
    for key, value in compare(args.reference, args.trials, args.seed).items():
        print(f"{key}: {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
