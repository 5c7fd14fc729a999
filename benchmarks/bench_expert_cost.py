"""CPU cost per verified demo of the global expert and of ``raft-gym generate``'s work: this checkout vs
baseline commits, in one run (issue 16, item 1).

    .venv/bin/python benchmarks/bench_expert_cost.py [--baselines c9a7d4e a3f48b4] [--current REV] [--per-family 6]
                                                     [--slots 10] [--seed 7] [--time-limit 3] [--repeats 1]
                                                     [--profile-top 25] [--json out.json]

Every tree (each baseline in a temporary ``git worktree``, the current one the working tree or ``--current``)
is measured in its own subprocesses with ``PYTHONPATH`` set to it (code versions never mix), one torch /
OpenMP thread, CPU seconds = ``time.process_time()`` around the measured calls (imports, problem loading and
one warm-up problem excluded). With ``--repeats`` R the trees take turns R times (the load of a shared machine
falls on all of them alike) and the CPU and demos are summed.

(a) expert: ``--per-family`` problems per scene family that the ``--select`` tree's ``GlobalExpert(time_limit)``
    solves (its sampler, seeds 0, 1, … over the three problem types, at most 4 per family and type), stored as
    plain data (obstacles, q_start, q_goal) and planned by every tree as the same queries with ``seed=i``;
    CPU s per verified demo = CPU / demos; the trajectories are compared bit for bit (sha256) with every
    baseline's.
(b) generate: ``--slots`` slots of ``generate``'s work on the mixed stream, replayed identically in every tree:
    slot j draws (scene type, problem type) from ``default_rng([seed, j])`` with generate's mix, then up to 10
    problem seeds; an attempt is the tree's ``sample_problem(scene type, problem type, seed)`` and
    ``GlobalExpert(time_limit=…).plan(problem, seed=seed)`` (what a shard does per attempt, without the file
    writing), the first verified plan fills the slot; unsolvable and rejected problems count. CPU s per demo
    = CPU / demos. ``--extra-settings TL[:RANGE[:CLOCK]] …`` adds the current tree's (b) at other OMPL time
    limits, RRT-Connect ranges (``GlobalExpert(planner_range=…)``, ``0``: OMPL's) and time-limit clocks
    (``wall`` / ``cpu``): generate's own settings (``--time-limit``, ``--planner-range``, ``--clock``; its
    defaults 2:1:cpu), which change which problems are solved, not the global expert's defaults.
Then a cProfile pass (process-time clock) of (a) and (b) per tree: top cumulative entries.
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
#: c9a7d4e: before MπNets' exact validity rule (issue 14); a3f48b4: the commit before the compiled screens
DEFAULT_BASELINES = ("c9a7d4e", "a3f48b4")
FAMILIES = ("tabletop", "cubby", "merged_cubby", "dresser")
PROBLEM_TYPES = ("task_oriented", "neutral_start", "neutral_goal")
SCENE_MIX = {"tabletop": 1 / 3, "cubby": 1 / 6, "merged_cubby": 1 / 6, "dresser": 1 / 3}  # generate's mix
PROBLEM_MIX = {"task_oriented": 1 / 2, "neutral_start": 1 / 4, "neutral_goal": 1 / 4}
MAX_ATTEMPTS = 10  # generate's default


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
    """Problems of each family that this tree's expert solves (the ``--select`` tree runs it)."""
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


def _measured(args, work):
    """(work's value, CPU s of it, profile lines or None)."""
    import cProfile
    import time

    profiler = cProfile.Profile(time.process_time) if args.profile else None
    t = time.process_time()
    if profiler:
        profiler.enable()
    value = work()
    if profiler:
        profiler.disable()
    cpu = time.process_time() - t
    return value, cpu, _profile_summary(profiler, args.profile_top) if profiler else None


def _expert(args) -> dict:
    import hashlib

    from raft_gym.experts import GlobalExpert

    problems = json.loads(Path(args.problems).read_text())["problems"]
    queries = [_query(p) for p in problems]
    _warm_up(args.time_limit)
    with GlobalExpert(time_limit=args.time_limit) as expert:
        results, cpu, profile = _measured(args, lambda: [expert.plan(q, seed=i) for i, q in enumerate(queries)])
    digests = [None if r is None else hashlib.sha256(r.trajectory.tobytes()).hexdigest()[:16] for r in results]
    by_family = {f: sum(d is not None for d, p in zip(digests, problems) if p["family"] == f) for f in FAMILIES}
    return {"problems": len(problems), "demos": sum(d is not None for d in digests), "cpu_s": cpu,
            "demos_by_family": by_family, "digests": digests, "profile": profile}


def _stream(args) -> dict:
    import numpy as np

    from raft_gym.experts import GlobalExpert
    from raft_gym.problems import sample_problem

    def draw(rng, mix):
        return list(mix)[int(rng.choice(len(mix), p=list(mix.values())))]

    def run(expert):  # generate's / the split builder's attempt loop, spelled out: old trees must run it too
        demos, attempts, failures = 0, 0, {}
        for j in range(args.slots):
            rng = np.random.default_rng([args.seed, j])
            scene, kind = draw(rng, SCENE_MIX), draw(rng, PROBLEM_MIX)
            for _ in range(MAX_ATTEMPTS):
                seed = int(rng.integers(2**62))
                attempts += 1
                try:
                    problem = sample_problem(scene, kind, seed)
                except RuntimeError:
                    failures["sampling"] = failures.get("sampling", 0) + 1
                    continue
                if expert.plan(problem, seed=seed) is not None:
                    demos += 1
                    break
                last = getattr(expert, "last_result", None)
                reason = f"{scene}: {(getattr(last, 'reason', None) or 'failed').split(' (')[0]}"
                failures[reason] = failures.get(reason, 0) + 1
        return demos, attempts, failures

    _warm_up(args.time_limit)
    extra = {} if args.planner_range is None else {"planner_range": args.planner_range}
    if args.clock is not None:
        extra["clock"] = args.clock
    with GlobalExpert(time_limit=args.time_limit, **extra) as expert:
        (demos, attempts, failures), cpu, profile = _measured(args, lambda: run(expert))
    return {"demos": demos, "slots": args.slots, "attempts": attempts, "failures": failures, "cpu_s": cpu,
            "profile": profile}


def _worker(argv: list[str]) -> None:
    import torch

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("job", choices=("select", "expert", "stream"))
    p.add_argument("--problems")
    p.add_argument("--per-family", type=int, default=6)
    p.add_argument("--slots", type=int, default=10)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--time-limit", type=float, default=3.0)
    p.add_argument("--planner-range", type=float)
    p.add_argument("--clock", choices=("wall", "cpu"))
    p.add_argument("--profile", action="store_true")
    p.add_argument("--profile-top", type=int, default=25)
    args = p.parse_args(argv)
    result = {"select": _select, "expert": _expert, "stream": _stream}[args.job](args)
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


def _add(total: dict | None, part: dict) -> dict:
    """Sum of repeated measurements (CPU, demos, attempts, failures; the first's digests and profile)."""
    if total is None:
        return part
    out = dict(total)
    for key in ("cpu_s", "demos", "attempts", "problems", "slots"):
        if key in part:
            out[key] = total[key] + part[key]
    if "failures" in part:
        out["failures"] = {k: total["failures"].get(k, 0) + part["failures"].get(k, 0)
                           for k in {*total["failures"], *part["failures"]}}
    if "digests" in part:
        out["same_digests_each_run"] = total.get("same_digests_each_run", True) and part["digests"] == total["digests"]
    return out


def main(argv=None) -> dict:
    if argv is None and sys.argv[1:2] == ["--worker"]:
        _worker(sys.argv[2:])
        return {}
    from raft_gym.validate import check_int, check_positive

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baselines", nargs="+", default=list(DEFAULT_BASELINES), help="baseline commits "
                   "(default: %(default)s)")
    p.add_argument("--current", help="measure this commit (in a worktree) instead of the working tree")
    p.add_argument("--select", help="the tree whose expert picks the (a) problems (default: the last baseline)")
    p.add_argument("--per-family", type=int, default=6, help="solved problems per family in the expert set")
    p.add_argument("--slots", type=int, default=10, help="slots of the (b) stream")
    p.add_argument("--seed", type=int, default=7, help="(b) stream seed")
    p.add_argument("--time-limit", type=float, default=3.0, help="OMPL time limit (s) of both measurements")
    p.add_argument("--extra-settings", nargs="*", default=[], metavar="TL[:RANGE[:CLOCK]]",
                   help="more (b) runs of the current tree: OMPL time limit [, RRT-Connect range (0: OMPL's) "
                        "[, clock wall / cpu]]")
    p.add_argument("--repeats", type=int, default=1, help="turns of every tree (sums are reported)")
    p.add_argument("--profile-top", type=int, default=25, help="cumulative cProfile entries shown per run (0: none)")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    for name in ("per_family", "slots", "repeats"):
        check_int(name, getattr(args, name), 1)
    check_int("profile_top", args.profile_top, 0)
    extras = []
    for spec in args.extra_settings:
        parts = spec.split(":")
        try:
            numbers = tuple(float(x) for x in parts[:2])
        except ValueError:
            numbers = ()
        clock = parts[2] if len(parts) == 3 else None
        if len(numbers) != min(len(parts), 2) or len(parts) > 3 or clock not in (None, "wall", "cpu") or not (
                numbers[0] > 0 and (len(numbers) < 2 or numbers[1] >= 0)):
            p.error(f"--extra-settings takes TL, TL:RANGE or TL:RANGE:CLOCK (TL > 0, RANGE >= 0, CLOCK wall / "
                    f"cpu), got {spec!r}")
        extras.append((*numbers, *([clock] if clock else [])))
    check_positive("time_limit", args.time_limit)
    common = ["--time-limit", str(args.time_limit), "--profile-top", str(max(args.profile_top, 1))]
    tmp = Path(tempfile.mkdtemp(prefix="bench_expert_cost_"))
    trees = {}
    for rev in [*args.baselines, *([args.current] if args.current else [])]:
        trees[rev] = tmp / rev
        subprocess.run(["git", "worktree", "add", "--detach", str(trees[rev]), rev], cwd=REPO, check=True,
                       capture_output=True)
    current = args.current or "current"
    if not args.current:
        trees["current"] = REPO
    dirty = not args.current and subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "raft_gym"],
                                                 cwd=REPO).returncode
    names = {rev: _commit(tree) + ("+dirty" if rev == "current" and dirty else "") for rev, tree in trees.items()}
    report = {"commits": names, "current": current, "args": vars(args), "sides": {}}
    try:
        problems = tmp / "problems.json"
        selected = _run(trees[args.select or args.baselines[-1]], ["select", "--per-family", str(args.per_family),
                                                                   *common])
        problems.write_text(json.dumps(selected))
        report["expert_set"] = [{k: p[k] for k in ("family", "problem_type", "seed")} for p in selected["problems"]]
        sides = report["sides"]
        stream = ["stream", "--slots", str(args.slots), "--seed", str(args.seed)]
        for _ in range(args.repeats):
            for rev, tree in trees.items():
                side = sides.setdefault(rev, {})
                side["expert"] = _add(side.get("expert"), _run(tree, ["expert", "--problems", str(problems), *common]))
                side["stream"] = _add(side.get("stream"), _run(tree, [*stream, *common]))
            for extra in extras:
                key = f"stream {extra[0]:g} s" + "".join(f" {x}" for x in extra[2:]) + (
                    f" r{extra[1]:g}" if len(extra) > 1 else "")
                more = ["--planner-range", str(extra[1])] if len(extra) > 1 and extra[1] > 0 else []
                more += ["--clock", extra[2]] if len(extra) > 2 else []
                sides[current][key] = _add(sides[current].get(key), _run(trees[current], [
                    *stream, "--time-limit", str(extra[0]), *more, "--profile-top", "1"]))
        if args.profile_top:
            for rev, tree in trees.items():
                sides[rev]["expert_profile"] = _run(tree, ["expert", "--problems", str(problems), "--profile",
                                                           *common])["profile"]
                sides[rev]["stream_profile"] = _run(tree, [*stream, "--profile", *common])["profile"]
    finally:
        for tree in trees.values():
            if tree != REPO:
                subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    _print(report)
    if args.json:
        from raft_gym.files import write_json_atomic

        write_json_atomic(args.json, report)
    return report


def _print(report: dict) -> None:
    sides, current, names = report["sides"], report["current"], report["commits"]
    print(f"CPU s per verified demo, one thread, {report['args']['repeats']} turn(s) per tree; current = "
          f"{names[current]}")
    print(f"{'tree':<16}{'measurement':<22}{'demos':>12}{'attempts':>10}{'CPU s':>9}{'s/demo':>8}"
          f"{'current is':>12}{'same paths':>12}")
    for rev, side in sides.items():
        for key in [k for k in side if k == "expert" or k.startswith("stream") and not k.endswith("profile")]:
            m = side[key]
            base = sides[current].get(key) or {}
            per = m["cpu_s"] / max(m["demos"], 1)
            ratio = per / (base["cpu_s"] / max(base["demos"], 1)) if base else float("nan")
            demos = f"{m['demos']}/{m['problems'] if key == 'expert' else m['slots']}"
            same = ""
            if key == "expert" and rev != current:
                same = f"{sum(a == b and a is not None for a, b in zip(m['digests'], base['digests']))}/" \
                       f"{sum(b is not None for b in base['digests'])}"
            print(f"{names[rev]:<16}{('(a) expert' if key == 'expert' else '(b) ' + key):<22}{demos:>12}"
                  f"{m.get('attempts', ''):>10}{m['cpu_s']:>9.1f}{per:>8.3f} "
                  f"{'' if rev == current else f'{ratio:.2f}x cheaper':>12}{same:>12}")
    for rev, side in sides.items():
        for key in [k for k in side if k.startswith("stream") and not k.endswith("profile")]:
            print(f"{names[rev]} (b) {key} failures: {side[key]['failures']}")
    for rev, side in sides.items():
        for key in ("expert_profile", "stream_profile"):
            if side.get(key):
                print(f"\n--- {names[rev]} {key} (cumulative, process time)")
                print("\n".join(side[key]))


if __name__ == "__main__":
    main()
