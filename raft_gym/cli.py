"""The ``raft-gym`` command line. Each subcommand is a thin wrapper around a library function.

    raft-gym world-demo  FK, multi-solution IK, spline and clearance of a sample problem, as a table
    raft-gym bench    speed of the geometry kernels (FK, Jacobian, signed distance, pybullet, IK)
    raft-gym generate expert demonstrations (global / hybrid / both) in resumable compact shards (multi-process)
    raft-gym merge    export the shards of a generate run as one HDF5 file in MπNets' layout
    raft-gym make-split  build, checksum and register a frozen benchmark split
    raft-gym export   write a split or problems file in another format (robometrics YAML, mpinets-json, …)

The learning subcommands (demo, pretrain, evaluate, prefs, finetune) are added on top of this parser by
:mod:`agents.cli`, the console script, since ``raft_gym`` never imports ``agents``.

File arguments are checked before the work starts, and a bad one (missing, the wrong kind, unwritable,
corrupt) ends the command with ``raft-gym <command>: error: <file>: <what is wrong>`` on stderr, exit status 2
and no traceback: the library reports such files as a ValueError or OSError naming them.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys

from raft_gym.validate import check_input_directory, check_output_directory, check_output_file


def _one_line(error: Exception) -> str:
    """An error as one line; an OSError as ``<file>: <reason>``."""
    if isinstance(error, OSError) and error.filename is not None:
        text = f"{error.filename}: {error.strerror or error}"
    else:
        text = str(error)
    return " ".join(text.split())


def _reporting_file_errors(command):
    """``command(args)`` with a ValueError / OSError (a bad argument or file) reported in one line, status 2."""
    @functools.wraps(command)
    def run(args: argparse.Namespace) -> int:
        try:
            return command(args)
        except (ValueError, OSError) as e:
            print(f"raft-gym {args.command}: error: {_one_line(e)}", file=sys.stderr)
            return 2

    return run


def _cmd_demo(args: argparse.Namespace) -> int:
    from raft_gym.demo import run_demo

    print(run_demo(seed=args.seed, device=args.device))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from raft_gym.bench import format_results, run_benchmarks

    if args.json:
        check_output_file("--json", args.json)
    results = run_benchmarks(device=args.device, quick=args.quick, seed=args.seed, threads=args.threads,
                             compare_ik=args.compare_ik)
    print(format_results(results))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
        print(f"wrote {args.json}")
    return 0


def _cmd_generate(args: argparse.Namespace) -> int:
    from raft_gym.data.generate import GenerateConfig, generate

    check_output_directory("--out", args.out)
    cfg = GenerateConfig(out=args.out, num_demos=args.num_demos, scene=args.scene, problem_type=args.problem_type,
                         workers=args.workers, shard_size=args.shard_size, planner=args.planner,
                         time_limit=args.time_limit, seed=args.seed, backend=args.backend,
                         max_attempts=args.max_attempts, progress=not args.no_progress, expert=args.expert,
                         planner_range=args.planner_range, clock=args.clock, type_mix=args.type_mix)
    try:
        manifest = generate(cfg)
    except ImportError as e:  # the ray backend without the ray extra
        print(f"raft-gym generate: {e}", file=sys.stderr)
        return 2
    counts = manifest["counts"]
    solved = counts["solved_fraction"]
    print(f"{counts['demos']} demos in {len(manifest['shards'])} shards under {args.out} "
          f"(solved {'-' if solved is None else f'{100 * solved:.0f}%'} of {counts['attempts']} sampled problems, "
          f"{counts['empty_slots']} empty slots)")
    for scene, rate in counts["demos_per_s_per_core"].items():
        print(f"  {scene:13s} {rate:.3f} demos/s per core" if rate else f"  {scene:13s} -")
    return 0


def _cmd_merge(args: argparse.Namespace) -> int:
    from raft_gym.data.demo_set import merge_run

    check_input_directory("dir", args.dir)
    check_output_file("--out", args.out)
    print(f"wrote {merge_run(args.dir, args.out)}")
    return 0


def _cmd_upgrade_shards(args: argparse.Namespace) -> int:
    from raft_gym.data.demo_set import upgrade_demo_set

    for directory in args.dirs:
        check_input_directory("dir", directory)
        print(f"{directory}: {upgrade_demo_set(directory)} shard(s) upgraded to the current format")
    return 0


def _planner_range(text: str) -> float | None:
    """--planner-range: a number of rad (checked by GenerateConfig) or 'ompl' (None: OMPL's default)."""
    if text == "ompl":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of rad or 'ompl', got {text!r}") from None


def _parse_counts(text: str) -> dict[str, int]:
    counts = {}
    for part in text.split(","):
        scene, sep, n = part.partition("=")
        if not sep or not n.strip().isdigit():
            raise argparse.ArgumentTypeError(f"counts must look like tabletop=600,cubby=300, got {text!r}")
        counts[scene.strip()] = int(n)
    return counts


def _cmd_make_split(args: argparse.Namespace) -> int:
    from raft_gym.data.classify import DEFAULT_EXPERT, DEFAULT_HYBRID_EXPERT
    from raft_gym.data.split_build import make_split
    from raft_gym.data.splits import split_info

    if args.work_dir is not None:
        check_output_directory("--work-dir", args.work_dir)
    if args.root is not None:
        check_output_directory("--root", args.root)
    expert = {**DEFAULT_EXPERT, **({"planner": args.planner} if args.planner else {}),
              **({"time_limit": args.time_limit} if args.time_limit else {})}
    hybrid = {**DEFAULT_HYBRID_EXPERT, **({"planner": args.hybrid_planner} if args.hybrid_planner else {}),
              **({"time_limit": args.hybrid_time_limit} if args.hybrid_time_limit else {})}
    uses_hybrid = args.hybrid_planner or args.hybrid_time_limit
    path = make_split(args.name, args.counts, args.seed, expert, version=args.version, root=args.root,
                      definition=args.definition, hybrid_expert=hybrid if uses_hybrid else None,
                      workers=args.workers, max_attempts=args.max_attempts, batch_size=args.batch_size,
                      work_dir=args.work_dir, progress=not args.no_progress)
    info = split_info(args.name, args.root)
    build = info["build"]
    print(f"wrote {path} ({info['num_problems']} problems, {info['definition']}, version {info['version']}, "
          f"sha256 {info['sha256'][:16]}…, {path.stat().st_size / 1e6:.2f} MB); build {build['wall_s']:.0f} s wall "
          f"on {build['workers']} worker(s), {100 * build['solved_fraction']:.0f}% of {build['attempts']} sampled "
          f"problems met the definition")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from raft_gym.engine import resolve_split
    from raft_gym.formats import read_problem_file, write_problem_file

    out = check_output_file("--out", args.out)
    problems = read_problem_file(resolve_split(args.split), goal_frame=args.goal_frame)
    write_problem_file(out, problems, args.format, goal_frame=args.written_goal_frame)
    print(f"wrote {out} ({len(problems)} problems, {args.format}, {out.stat().st_size / 1e6:.2f} MB)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="raft-gym", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("world-demo", help="FK + IK + spline + clearance of a sample problem, printed as a table")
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
    bench.set_defaults(func=_reporting_file_errors(_cmd_bench))

    from raft_gym.data.generate import BACKENDS, EXPERTS, GenerateConfig
    from raft_gym.data.shards import TYPE_MIXES
    from raft_gym.problems import PROBLEM_TYPES
    from raft_gym.scene.scenes import SCENE_TYPES
    from raft_gym.experts.ompl_tools import CLOCKS, PLANNERS

    gen = sub.add_parser("generate", help="expert demos in resumable compact shards (rerun to resume)",
                         description="Sample problems, solve them with the global (or hybrid) expert and write "
                                     "verified demos as compact shard_KKKKK.npz files (the seeds that rebuild each "
                                     "scene, start and goal, the global expert's simplified path, dense float32 "
                                     "hybrid paths; docs/DATA.md) plus manifest.json (checksums, "
                                     "counts, command, commit) under --out. Killed and run again with the same "
                                     "arguments, it redoes only the unfinished shards.")
    gen.add_argument("--out", required=True, help="output directory (shards + manifest.json)")
    gen.add_argument("--num-demos", type=int, required=True)
    gen.add_argument("--scene", default="mixed", choices=(*SCENE_TYPES, "mixed"))
    gen.add_argument("--problem-type", default="mixed", choices=(*PROBLEM_TYPES, "mixed"))
    gen.add_argument("--workers", type=int, default=1, help="worker processes (one torch thread each)")
    gen.add_argument("--shard-size", type=int, default=100, help="demos per shard")
    gen.add_argument("--planner", default="rrtconnect", choices=PLANNERS)
    gen.add_argument("--time-limit", type=float, default=GenerateConfig.time_limit,
                     help="OMPL seconds per problem (of --clock)")
    gen.add_argument("--clock", default=GenerateConfig.clock, choices=CLOCKS,
                     help="the global expert's time limit counts this process's CPU time (default: the same work "
                          "however loaded the machine is) or wall-clock time (MπNets' semantics)")
    gen.add_argument("--planner-range", type=_planner_range, default=GenerateConfig.planner_range,
                     help="the global expert's RRT-Connect extension length in rad (default %(default)s), or "
                          "'ompl' for OMPL's own (0.2 x the joint space's extent)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--backend", default="mp", choices=BACKENDS, help="multiprocessing or ray (the ray extra)")
    gen.add_argument("--max-attempts", type=int, default=10, help="problems tried per demo slot")
    gen.add_argument("--expert", default="global", choices=EXPERTS,
                     help="global: OMPL joint-space demos (default); hybrid: task-space plan + reactive controller "
                          "demos in hybrid_solutions; both: global-solved problems with their hybrid demo too")
    gen.add_argument("--type-mix", default=GenerateConfig.type_mix, choices=tuple(TYPE_MIXES),
                     help="problem types of a mixed run: upstream's (task-oriented 1/2, neutral 1/4 + 1/4) or the "
                          "test splits' thirds")
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    gen.set_defaults(func=_reporting_file_errors(_cmd_generate))

    merge = sub.add_parser("merge", help="export the shards of a generate run as one HDF5 file (MπNets' layout)",
                           description="Check the shards of a finished raft-gym generate directory against its "
                                       "manifest and write all rows as one HDF5 file in MπNets' layout "
                                       "(global_solutions, hybrid_solutions, cuboid_* / cylinder_*) plus "
                                       "raft_gym's extras.")
    merge.add_argument("dir", help="a raft-gym generate --out directory")
    merge.add_argument("--out", required=True, help="the .h5 file to write")
    merge.set_defaults(func=_reporting_file_errors(_cmd_merge))

    upgrade = sub.add_parser("upgrade-shards", help="rewrite a generate directory's format 2 shards as format 3",
                             description="Rewrite the finished format 2 shards of raft-gym generate directories as "
                                         "format 3 (the same rows; tolerant fingerprints in place of exact hashes, "
                                         "which another CPU's BLAS breaks), updating their manifests. Run it where "
                                         "the shards rebuild bit for bit (e.g. with the writer's OPENBLAS_CORETYPE).")
    upgrade.add_argument("dirs", nargs="+", help="raft-gym generate --out directories")
    upgrade.set_defaults(func=_reporting_file_errors(_cmd_upgrade_shards))

    from raft_gym.data.split_build import HYBRID_BATCH
    from raft_gym.data.splits import DEFINITIONS

    split = sub.add_parser("make-split", help="build, checksum and register a frozen benchmark split",
                           description="Sampled problems that meet a definition (global: the global expert joins "
                                       "start and goal; hybrid / both: the hybrid expert succeeds, goal revised, "
                                       "and for both the global expert solves the revised problem; global_only / "
                                       "hybrid_only: the exclusive classes), stored as gzip JSON and registered "
                                       "(version, sha256) in the splits index.")
    split.add_argument("name", help="split name (the recipes, e.g. mini, global_solvable, hybrid_solvable, "
                                    "both_solvable, <those>_mini, have default counts, definition, seed and version)")
    split.add_argument("--definition", default=None, choices=tuple(DEFINITIONS),
                       help="default: the recipe's, else global")
    split.add_argument("--counts", type=_parse_counts, default=None, help="e.g. tabletop=600,cubby=300,...")
    split.add_argument("--seed", type=int, default=None, help="default: the recipe's, else 0")
    split.add_argument("--version", type=int, default=None,
                       help="default: the recipe's, else 1 (a re-cut needs a higher version than the registered)")
    split.add_argument("--workers", type=int, default=1)
    split.add_argument("--planner", default=None, choices=PLANNERS, help="global expert (default: rrtconnect)")
    split.add_argument("--time-limit", type=float, default=None, help="global expert OMPL seconds (default 10)")
    split.add_argument("--hybrid-planner", default=None, choices=PLANNERS,
                       help="hybrid expert's task-space planner (default: rrtconnect)")
    split.add_argument("--hybrid-time-limit", type=float, default=None,
                       help="hybrid expert's task-space OMPL seconds (default 5)")
    split.add_argument("--max-attempts", type=int, default=None,
                       help="problems tried per slot (default: the recipe's, else 20 for global, 1000 for the "
                            "classified definitions, 3000 for hybrid_only); a classified build stops at the first "
                            "slot that runs out")
    split.add_argument("--batch-size", type=int, default=HYBRID_BATCH,
                       help="problems per batched hybrid-expert call (classified definitions)")
    split.add_argument("--work-dir", default=None,
                       help="log finished slots / classified problems here so a killed build resumes (share it "
                            "between builds: each problem is classified once)")
    split.add_argument("--root", default=None, help="splits directory (default: the bundled raft_gym/data/splits)")
    split.add_argument("--no-progress", action="store_true")
    split.set_defaults(func=_reporting_file_errors(_cmd_make_split))

    from raft_gym.formats import WRITE_FORMATS
    from raft_gym.formats.robometrics import GOAL_FRAMES

    export = sub.add_parser("export", help="write a split or problems file in another format",
                            description="Read a bundled split (by name) or a problems file of any supported format "
                                        "(detected by content) and write it in --format.")
    export.add_argument("--split", required=True, help="bundled split name or problems file (any format)")
    export.add_argument("--format", required=True, choices=WRITE_FORMATS,
                        help="robometrics: cuRobo / robometrics YAML; robometrics-extras: the same plus our region "
                             "rule, seeds and info (exact round trip); mpinets-json / mpinets-pickle: MπNets' "
                             "test-set structure; raft-gym: our JSON (.gz: gzip)")
    export.add_argument("--out", required=True, help="output file")
    export.add_argument("--goal-frame", default="auto", choices=GOAL_FRAMES,
                        help="frame of a robometrics input's goal poses (auto: from its goal_ik)")
    export.add_argument("--written-goal-frame", default="panda_hand", choices=GOAL_FRAMES[1:],
                        help="frame of the robometrics output's goal poses (cuRobo plans panda_hand)")
    export.set_defaults(func=_reporting_file_errors(_cmd_export))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
