"""Speed of the foundation kernels: FK, Jacobian, sphere clearance, pybullet contact check, IK.

    .venv/bin/python benchmarks/bench_foundation.py [--device cuda] [--json out.json]

Same measurement as `raft-gym bench` (both call raft_gym.bench.run_benchmarks).
"""
import sys

from raft_gym.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
