"""CPU cost per verified demo of the global expert and of ``raft-gym generate``: this checkout vs a baseline commit,
in one run (issue 16, item 1).

    .venv/bin/python benchmarks/bench_expert_cost.py [--baseline 9dc587e] [--per-family 6] [--num-demos 10]
                                                     [--seed 7] [--time-limit 3] [--profile-top 25] [--json out.json]

The baseline is checked out in a temporary ``git worktree``; every measurement runs in its own subprocess with
``PYTHONPATH`` set to one of the two trees (so the code versions never mix), one torch / OpenMP thread, CPU
seconds = ``time.process_time()`` of that process around the measured calls (imports and problem loading
excluded, and one warm-up problem planned first). Default baseline: 9dc587e, the commit this work started
from; ``--baseline c9a7d4e`` works too; ``--current REV`` measures a commit instead of the working tree.

(a) expert: ``--per-family`` problems per scene family that the *baseline's* ``GlobalExpert(time_limit)`` solves
    (sampled by the baseline's sampler from seeds 0, 1, … over the three problem types, at most 4 per family
    and type), stored as plain data (obstacles, q_start, q_goal) and planned on both sides as the same
    ``(obstacles, q_start, q_goal)`` queries with ``seed=i``; CPU s per verified demo = CPU / demos.
(b) generate: ``GenerateConfig(num_demos, workers=1, time_limit, seed)`` (mixed families, unsolvable and
    rejected problems included), CPU s per demo = CPU of ``generate`` / demos written.
Then a cProfile pass of each (expert set and generate with ``--profile-demos``) per side: top cumulative entries.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "9dc587e"  # the commit this speed-up started from
FAMILIES = ("tabletop", "cubby", "merged_cubby", "dresser")
PROBLEM_TYPES = ("task_oriented", "neutral_start", "neutral_goal")


# ------------------------------------------------------------------------------------------ in a worker process
def _obstacle_data(o) -> dict:
    if hasattr(o, "dims"):
        return {"type": "cuboid", "center": list(map(float, o.center)), "dims": list(map(float, o.dims)),
                "quat": list(map(float, o.quat))}
    return {"type": "cylinder", "center": list(map(float, o.center)), "radius": float(o.radius),
            "height": float(o.height), "quat": list(map(float, o.quat))}


def _query(data: dict):
    import numpy as np
    from raft_gym.scene.primitives import Cuboid, Cylinder

    obstacles = [Cuboid(o["center"], o["dims"], o["quat"]) if o["type"] == "cuboid" else
                 Cylinder(o["center"], o["radius"], o["height"], o["quat"]) for o in data["obstacles"]]
    return obstacles, np.array(data["q_start"]), np.array(data["q_goal"])


def _profile_summary(profiler, top: int) -> list[str]:
    import io
    import pstats

    out = io.StringIO()
    pstats.Stats(profiler, stream=out).sort_stats("cumulative").print_stats(top)
    lines = [ln.rstrip() for ln in out.getvalue().splitlines() if ln.strip()]
    start = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls")), 0)
    return [ln.replace(str(REPO), ".") for ln in lines[start:]]


def _warm_up(time_limit: float) -> None:
    """One sampled and planned tabletop problem, so that one-time set-up (imports, caches) is not measured."""
    from raft_gym.experts import GlobalExpert
    from raft_gym.problems import sample_problem

    problem = sample_problem("tabletop", "task_oriented", 1)
    with GlobalExpert(time_limit=time_limit) as expert:
        expert.plan((problem.obstacles, problem.q_start, problem.q_goal), seed=0)


def _select(args) -> dict:
    """Problems of each family that this tree's expert solves (the baseline side runs it)."""
    from raft_gym.experts import GlobalExpert
    from raft_gym.problems import sample_problem

    chosen = []
    with GlobalExpert(time_limit=args.time_limit) as expert:
        for family in FAMILIES:
            found = 0
            for seed in range(4):
                for kind in PROBLEM_TYPES:
                    if found >= args.per_family:
                        break
                    try:
                        problem = sample_problem(family, kind, seed)
                    except RuntimeError:
                        continue
                    if expert.plan((problem.obstacles, problem.q_start, problem.q_goal), seed=len(chosen)):
                        chosen.append({"family": family, "problem_type": kind, "seed": seed,
                                       "obstacles": [_obstacle_data(o) for o in problem.obstacles],
                                       "q_start": problem.q_start.tolist(), "q_goal": problem.q_goal.tolist()})
                        found += 1
    return {"problems": chosen}


def _expert(args) -> dict:
    import cProfile
    import time

    from raft_gym.experts import GlobalExpert

    problems = json.loads(Path(args.problems).read_text())["problems"]
    queries = [_query(p) for p in problems]
    _warm_up(args.time_limit)
    profiler = cProfile.Profile() if args.profile else None
    with GlobalExpert(time_limit=args.time_limit) as expert:
        t = time.process_time()
        if profiler:
            profiler.enable()
        solved = [expert.plan(q, seed=i) is not None for i, q in enumerate(queries)]
        if profiler:
            profiler.disable()
        cpu = time.process_time() - t
    by_family = {f: sum(s for s, p in zip(solved, problems) if p["family"] == f) for f in FAMILIES}
    return {"problems": len(problems), "demos": sum(solved), "cpu_s": cpu, "demos_by_family": by_family,
            "profile": _profile_summary(profiler, args.profile_top) if profiler else None}


def _generate(args) -> dict:
    import cProfile
    import time

    from raft_gym.data.generate import GenerateConfig, generate

    _warm_up(args.time_limit)
    out = tempfile.mkdtemp(prefix="bench_expert_cost_")
    try:
        cfg = GenerateConfig(out=out, num_demos=args.num_demos, workers=1, time_limit=args.time_limit,
                             seed=args.seed, progress=False)
        profiler = cProfile.Profile() if args.profile else None
        t = time.process_time()
        if profiler:
            profiler.enable()
        manifest = generate(cfg)
        if profiler:
            profiler.disable()
        cpu = time.process_time() - t
    finally:
        shutil.rmtree(out, ignore_errors=True)
    counts = manifest["counts"]
    return {"demos": counts["demos"], "attempts": counts["attempts"], "empty_slots": counts["empty_slots"],
            "cpu_s": cpu, "profile": _profile_summary(profiler, args.profile_top) if profiler else None}


def _worker(argv: list[str]) -> None:
    import torch

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("job", choices=("select", "expert", "generate"))
    p.add_argument("--problems")
    p.add_argument("--per-family", type=int, default=6)
    p.add_argument("--num-demos", type=int, default=10)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--time-limit", type=float, default=3.0)
    p.add_argument("--profile", action="store_true")
    p.add_argument("--profile-top", type=int, default=25)
    args = p.parse_args(argv)
    result = {"select": _select, "expert": _expert, "generate": _generate}[args.job](args)
    print("RESULT " + json.dumps(result))


# ------------------------------------------------------------------------------------------ the driver
def _run(tree: Path, argv: list[str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", *argv], cwd=tree, env=env,
                          capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        raise RuntimeError(f"worker {argv} in {tree} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def _commit(tree: Path, rev: str = "HEAD") -> str:
    return subprocess.run(["git", "rev-parse", "--short", rev], cwd=tree, capture_output=True, text=True,
                          check=True).stdout.strip()


def main(argv=None) -> dict:
    if argv is None and sys.argv[1:2] == ["--worker"]:
        _worker(sys.argv[2:])
        return {}
    from raft_gym.validate import check_int, check_positive

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", default=DEFAULT_BASELINE, help="baseline commit (default: %(default)s)")
    p.add_argument("--current", help="measure this commit (in a second worktree) instead of the working tree")
    p.add_argument("--per-family", type=int, default=6, help="solved problems per family in the expert set")
    p.add_argument("--num-demos", type=int, default=10, help="demos of the generate run")
    p.add_argument("--profile-demos", type=int, default=4, help="demos of the profiled generate run (0: none)")
    p.add_argument("--seed", type=int, default=7, help="generate seed")
    p.add_argument("--time-limit", type=float, default=3.0, help="OMPL time limit (s) of both measurements")
    p.add_argument("--profile-top", type=int, default=25, help="cumulative cProfile entries shown per run")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    for name in ("per_family", "num_demos", "profile_top"):
        check_int(name, getattr(args, name), 1)
    check_int("profile_demos", args.profile_demos, 0)
    check_positive("time_limit", args.time_limit)
    common = ["--time-limit", str(args.time_limit), "--profile-top", str(args.profile_top)]
    tmp = Path(tempfile.mkdtemp(prefix="bench_expert_cost_"))
    base_tree = tmp / "baseline"
    subprocess.run(["git", "worktree", "add", "--detach", str(base_tree), args.baseline], cwd=REPO, check=True,
                   capture_output=True)
    trees = {"baseline": base_tree, "current": REPO}
    if args.current:
        trees["current"] = tmp / "current"
        subprocess.run(["git", "worktree", "add", "--detach", str(trees["current"]), args.current], cwd=REPO,
                       check=True, capture_output=True)
    dirty = not args.current and subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "raft_gym"],
                                                 cwd=REPO).returncode
    report = {"commits": {"baseline": _commit(base_tree), "current": _commit(trees["current"]) + (
        "+dirty" if dirty else "")}, "args": vars(args)}
    try:
        problems = tmp / "problems.json"
        selected = _run(base_tree, ["select", "--per-family", str(args.per_family), *common])
        problems.write_text(json.dumps(selected))
        report["expert_set"] = [{k: p[k] for k in ("family", "problem_type", "seed")} for p in selected["problems"]]
        for side, tree in trees.items():
            report[side] = {
                "expert": _run(tree, ["expert", "--problems", str(problems), *common]),
                "generate": _run(tree, ["generate", "--num-demos", str(args.num_demos), "--seed", str(args.seed),
                                        *common]),
                "expert_profile": _run(tree, ["expert", "--problems", str(problems), "--profile", *common])["profile"],
            }
            if args.profile_demos:
                report[side]["generate_profile"] = _run(tree, ["generate", "--num-demos", str(args.profile_demos),
                                                               "--seed", str(args.seed), "--profile", *common]
                                                        )["profile"]
    finally:
        for tree in {base_tree, trees["current"]} - {REPO}:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    _print(report)
    if args.json:
        from raft_gym.files import write_json_atomic

        write_json_atomic(args.json, report)
    return report


def _print(report: dict) -> None:
    b, c = report["baseline"], report["current"]
    print(f"baseline {report['commits']['baseline']}  current {report['commits']['current']}  "
          f"(CPU s per verified demo, one thread)")
    print(f"{'measurement':<34}{'baseline':>22}{'current':>22}{'ratio':>8}")
    for name in ("expert", "generate"):
        per = [s[name]["cpu_s"] / max(s[name]["demos"], 1) for s in (b, c)]
        cells = [f"{s[name]['demos']} demos {s[name]['cpu_s']:.1f} s {p:.3f}" for s, p in zip((b, c), per)]
        label = (f"(a) expert, {b['expert']['problems']} solved problems" if name == "expert" else
                 f"(b) generate, {report['args']['num_demos']} demos seed {report['args']['seed']}")
        print(f"{label:<34}{cells[0]:>22}{cells[1]:>22}{per[0] / per[1]:>7.2f}x")
    for side in ("baseline", "current"):
        for key in ("expert_profile", "generate_profile"):
            if report[side].get(key):
                print(f"\n--- {side} {key} (cumulative)")
                print("\n".join(report[side][key]))


if __name__ == "__main__":
    main()
