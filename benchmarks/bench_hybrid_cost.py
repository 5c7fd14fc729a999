"""CPU cost of the hybrid expert per problem at the split builder's settings: a baseline commit vs this checkout
(or another commit), with the verdicts and demos of both compared.

    .venv/bin/python benchmarks/bench_hybrid_cost.py [--baseline a3f48b4] [--current REV] [--batches 2]
                                                     [--families dresser tabletop] [--types task_oriented]
                                                     [--seed 900000] [--json out.json]

Per family, ``--batches`` batches of 8 problems (``HYBRID_BATCH``; ``--types`` cycled, seeds ``seed + i``)
are solved by ``solve_batch`` of the split builder's expert (``make_hybrid_expert(hybrid_settings(
DEFAULT_HYBRID_EXPERT))``, each problem's seed as its expert seed, as ``classify_problems``). Each batch runs
once per side, the two sides alternating, each in its own subprocess with ``PYTHONPATH`` on that side's tree
(a temporary ``git worktree``; ``--current`` omitted: this checkout), one torch / OpenMP thread; CPU seconds =
``time.process_time()`` around ``solve_batch`` (imports, sampling and one warm-up problem excluded), and apart
the part outside the task-space planner (whose wall-clock limit makes a timed-out plan burn whatever CPU the
machine gives it in 5 s, so its CPU varies with the load, not the code). Per
problem both sides' verdict, reason, task-plan status and sha256 of the demo (and of the tracked path) are
compared. The task-space plan has a wall-clock limit, so a problem whose plan finished on one side only is
reported apart (it also changes the batch the controller tracks, hence its neighbours' bits); every other
difference is a mismatch (exit status 1).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "a3f48b4"  # the hybrid expert / controller the hybrid_solvable build of 2026-12-20 runs
FAMILIES = ("tabletop", "cubby", "merged_cubby", "dresser")
PROBLEM_TYPES = ("task_oriented", "neutral_start", "neutral_goal")
BATCH = 8


def _digest(array) -> str | None:
    return None if array is None else hashlib.sha256(array.tobytes()).hexdigest()[:16]


def worker(family: str, seeds: list[int], types=PROBLEM_TYPES) -> dict:
    """Solve one batch in this process (PYTHONPATH picks the tree): CPU seconds and per-problem outcomes."""
    import torch

    torch.set_num_threads(1)
    import raft_gym
    from raft_gym.data.classify import DEFAULT_HYBRID_EXPERT, hybrid_settings, make_hybrid_expert
    from raft_gym.problems import sample_problem

    expert = make_hybrid_expert(hybrid_settings(DEFAULT_HYBRID_EXPERT))
    expert.solve(sample_problem("tabletop", "task_oriented", 0))  # warm-up: models, pybullet, OMPL
    problems = [sample_problem(family, types[s % len(types)], s) for s in seeds]
    plan, planning = expert.plan_task_space, [0.0]

    def timed_plan(*args, **kwargs):
        t = time.process_time()
        try:
            return plan(*args, **kwargs)
        finally:
            planning[0] += time.process_time() - t

    expert.plan_task_space = timed_plan
    t = time.process_time()
    results = expert.solve_batch(problems, [p.seed for p in problems])
    cpu = time.process_time() - t
    return {"tree": str(Path(raft_gym.__file__).parents[1]), "cpu": cpu, "plan_cpu": planning[0], "problems": [
        {"seed": s, "success": r.success, "reason": r.reason, "planned": r.task_path is not None,
         "demo": _digest(r.trajectory), "tracked": _digest(r.tracked_path), "plan_s": r.timings.get("task_plan")}
        for s, r in zip(seeds, results)]}


def _run_side(tree: Path, family: str, seeds: list[int], types: list[str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_hybrid_cost as b; "
            f"print(json.dumps(b.worker({family!r}, {seeds!r}, {tuple(types)!r})))")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tree, capture_output=True, text=True, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    if Path(result["tree"]).resolve() != tree.resolve():
        raise RuntimeError(f"the worker imported raft_gym from {result['tree']}, not {tree}")
    return result


def _compare(base: list[dict], cur: list[dict]) -> tuple[list, list]:
    """(mismatches, planner-margin differences) between the problems of one batch."""
    margin = [b["seed"] for b, c in zip(base, cur) if b["planned"] != c["planned"]]
    keys = ("success", "reason", "planned", "demo", "tracked")
    bad = [] if margin else [(b["seed"], {k: (b[k], c[k]) for k in keys if b[k] != c[k]})
                              for b, c in zip(base, cur) if any(b[k] != c[k] for k in keys)]
    return bad, margin


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline", default=DEFAULT_BASELINE)
    parser.add_argument("--current", default=None, help="a commit (default: this checkout)")
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    parser.add_argument("--batches", type=int, default=1, help="batches of 8 per family")
    parser.add_argument("--types", nargs="+", default=list(PROBLEM_TYPES), choices=PROBLEM_TYPES,
                        help="problem types, cycled over the seeds")
    parser.add_argument("--seed", type=int, default=900000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_hybrid_") as tmp:
        trees = {}
        for side, rev in (("baseline", args.baseline), ("current", args.current)):
            if rev is None:
                trees[side] = REPO
            else:
                trees[side] = Path(tmp) / side
                subprocess.run(["git", "worktree", "add", "--detach", str(trees[side]), rev], cwd=REPO, check=True,
                               capture_output=True)
        try:
            report = _measure(args, trees)
        finally:
            for side, rev in (("baseline", args.baseline), ("current", args.current)):
                if rev is not None:
                    subprocess.run(["git", "worktree", "remove", "--force", str(trees[side])], cwd=REPO,
                                   capture_output=True)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 1 if report["mismatches"] else 0


def _measure(args, trees: dict) -> dict:
    report = {"baseline": args.baseline, "current": args.current or "working tree", "families": {},
              "mismatches": [], "planner_margin": []}
    print(f"{'':22s} {'CPU s / problem, all':>25s} {'tracking + verification':>25s}")
    print(f"{'family':13s} {'problems':>8s} {'baseline':>9s} {'current':>8s} {'factor':>7s} {'baseline':>9s} "
          f"{'current':>8s} {'factor':>7s} {'solved':>7s}")
    for family in args.families:
        cpu = {"baseline": 0.0, "current": 0.0}
        rest = {"baseline": 0.0, "current": 0.0}  # tracking + verification: no wall-clock limit
        solved, n = 0, 0
        for k in range(args.batches):
            start = args.seed + BATCH * k
            seeds = list(range(start, start + BATCH))
            runs = {}
            for side in (("baseline", "current") if k % 2 == 0 else ("current", "baseline")):
                runs[side] = _run_side(trees[side], family, seeds, args.types)
                cpu[side] += runs[side]["cpu"]
                rest[side] += runs[side]["cpu"] - runs[side]["plan_cpu"]
            bad, margin = _compare(runs["baseline"]["problems"], runs["current"]["problems"])
            report["mismatches"] += [[family, *m] for m in bad]
            report["planner_margin"] += [[family, s] for s in margin]
            solved += sum(p["success"] for p in runs["current"]["problems"])
            n += len(seeds)
        factor, rest_factor = cpu["baseline"] / cpu["current"], rest["baseline"] / rest["current"]
        report["families"][family] = {"problems": n, "baseline_cpu": cpu["baseline"], "current_cpu": cpu["current"],
                                      "factor": factor, "baseline_track_verify_cpu": rest["baseline"],
                                      "current_track_verify_cpu": rest["current"], "track_verify_factor": rest_factor,
                                      "solved": solved}
        print(f"{family:13s} {n:8d} {cpu['baseline'] / n:9.2f} {cpu['current'] / n:8.2f} {factor:6.2f}x "
              f"{rest['baseline'] / n:9.2f} {rest['current'] / n:8.2f} {rest_factor:6.2f}x {solved:7d}", flush=True)
    total_b = sum(f["baseline_cpu"] for f in report["families"].values())
    total_c = sum(f["current_cpu"] for f in report["families"].values())
    report["factor"] = total_b / total_c
    rest_b = sum(f["baseline_track_verify_cpu"] for f in report["families"].values())
    rest_c = sum(f["current_track_verify_cpu"] for f in report["families"].values())
    report["track_verify_factor"] = rest_b / rest_c
    print(f"all: {total_b:.1f} → {total_c:.1f} CPU s ({report['factor']:.2f}x; tracking + verification "
          f"{rest_b:.1f} → {rest_c:.1f}, {report['track_verify_factor']:.2f}x); identical verdicts, reasons and "
          f"demos except: {report['mismatches'] or 'none'}; plan finished on one side only: "
          f"{report['planner_margin'] or 'none'}")
    return report


if __name__ == "__main__":
    sys.exit(main())
