"""The ``raft-gym`` command line. Each subcommand is a thin wrapper around a library function.

    raft-gym demo     FK, multi-solution IK, spline and clearance of a sample problem, as a table
    raft-gym bench    speed of the geometry kernels (FK, Jacobian, signed distance, pybullet, IK)

Later subcommands (generate, pretrain, finetune, evaluate) are added by the modules that implement them.
"""
from __future__ import annotations

import argparse
import json
import sys


def _cmd_demo(args: argparse.Namespace) -> int:
    from raft_gym.demo import run_demo

    print(run_demo(seed=args.seed, device=args.device))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from raft_gym.bench import format_results, run_benchmarks

    results = run_benchmarks(device=args.device, quick=args.quick, seed=args.seed, threads=args.threads,
                             compare_ik=args.compare_ik)
    print(format_results(results))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="raft-gym", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="FK + IK + spline + clearance of a sample problem, printed as a table")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--device", default="cpu")
    demo.set_defaults(func=_cmd_demo)

    bench = sub.add_parser("bench", help="measure configs/s of FK, Jacobian, signed distance, pybullet; IK ms")
    bench.add_argument("--device", default="cpu")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    bench.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    bench.add_argument("--compare-ik", action="store_true",
                       help="also time pytorch-kinematics' PseudoInverseIK on the same targets (slow)")
    bench.add_argument("--json", default=None, help="also write the results to this JSON file")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
