"""Two probes of the global expert at ``generate``'s settings (RRT-Connect range 1 rad, a CPU-time limit) that
say where its remaining cost is (issue 16, item 1; docs/RESULTS.md § "The global expert's cost").

    .venv/bin/python benchmarks/bench_expert_tail.py tail [--family dresser] [--problems 80] [--time-limit 8]
                                                          [--seed 20261222] [--json out.json]
    .venv/bin/python benchmarks/bench_expert_tail.py self-band [--problems 40] [--seed 5] [--json out.json]

``tail``: problems of one family (problem types cycled task, task, neutral start, neutral goal — generate's
type mix; problem seeds from ``default_rng(seed)``), each planned with a long CPU limit; the CPU seconds of
every ``plan`` call, and how many were solved within 0.25, 0.5, 1, 2, 3, 5 s and the limit: how much a
shorter limit would lose and what the failures cost.

``self-band``: every configuration the global expert's checker sends to ``BulletVerifier.generator_valid(q,
self_clear=…)`` while planning problems of the four families in turn (types cycled; 2 s of CPU each) — its
pybullet bands and the final verification — with the checker's ``self_clear`` (MπNets' self spheres ≥
``VOUCHED_SELF_GAP`` apart, the rigid pair left out): how many it vouches for, and how many of those have a
high-detail or a low-detail bullet self contact (``self_contact_pairs``) — the assumption behind the skip.

One torch thread; CPU = ``time.process_time()``.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from raft_gym.experts import GlobalExpert
from raft_gym.files import write_json_atomic
from raft_gym.problems import sample_problem
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.sim import BulletVerifier
from raft_gym.validate import check_choice, check_int, check_positive

TAIL_TYPES = ("task_oriented", "task_oriented", "neutral_start", "neutral_goal")
BAND_TYPES = ("task_oriented", "neutral_start", "neutral_goal")
CUTS = (0.25, 0.5, 1.0, 2.0, 3.0, 5.0)


def _problems(families, types, n: int, seed: int):
    """(problem, seed) for n draws; a draw the sampler cannot fill is skipped."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        problem_seed = int(rng.integers(2**62))
        try:
            yield sample_problem(families[i % len(families)], types[i % len(types)], problem_seed), problem_seed
        except RuntimeError:
            continue


def tail(args) -> dict:
    rows = []
    with GlobalExpert(time_limit=args.time_limit, planner_range=1.0, clock="cpu") as expert:
        for problem, seed in _problems((args.family,), TAIL_TYPES, args.problems, args.seed):
            t = time.process_time()
            solved = expert.plan(problem, seed=seed) is not None
            cpu = time.process_time() - t
            rows.append({"type": problem.problem_type, "seed": seed, "solved": solved, "cpu_s": cpu})
    cpu = np.array([r["cpu_s"] for r in rows if r["solved"]])
    return {"problems": len(rows), "solved": len(cpu), "unsolved": len(rows) - len(cpu),
            "solved_within": {f"{c:g}": int((cpu <= c).sum()) for c in (*CUTS, args.time_limit)}, "rows": rows}


def self_band(args) -> dict:
    seen = []
    asked = BulletVerifier.generator_valid

    def recording(verifier, q, self_clear=None):
        if self_clear is not None:  # the global expert's checker: its bands and the final verification
            for x, far in zip(np.atleast_2d(q), self_clear):
                seen.append((bool(far), bool(verifier.self_contact_pairs(x, "low")),
                             bool(verifier.self_contact_pairs(x, "high"))))
        return asked(verifier, q, self_clear)

    BulletVerifier.generator_valid = recording
    try:
        with GlobalExpert(time_limit=2.0, planner_range=1.0, clock="cpu") as expert:
            for problem, seed in _problems(SCENE_TYPES, BAND_TYPES, args.problems, args.seed):
                expert.plan(problem, seed=seed)
    finally:
        BulletVerifier.generator_valid = asked
    far, low, high = (np.array(c, bool) for c in zip(*seen)) if seen else (np.zeros(0, bool),) * 3
    return {"configurations": len(seen), "self_far": int(far.sum()),
            "self_far_high_detail_self_contact": int((far & high).sum()),
            "self_far_low_detail_self_contact": int((far & low).sum()),
            "self_near_high_detail_self_contact": int((~far & high).sum())}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("probe", choices=("tail", "self-band"))
    p.add_argument("--family", default="dresser", help="tail: the scene family")
    p.add_argument("--problems", type=int, help="problems drawn (tail: 80, self-band: 40)")
    p.add_argument("--time-limit", type=float, default=8.0, help="tail: CPU seconds a problem")
    p.add_argument("--seed", type=int, help="problem-seed generator (tail: 20261222, self-band: 5)")
    p.add_argument("--json", help="write the result here")
    args = p.parse_args(argv)
    is_tail = args.probe == "tail"
    defaults = {"problems": 80 if is_tail else 40, "seed": 20261222 if is_tail else 5}
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    try:
        check_choice("family", args.family, SCENE_TYPES)
        check_int("problems", args.problems, 1)
        check_positive("time_limit", args.time_limit)
    except ValueError as err:
        p.error(str(err))
    torch.set_num_threads(1)
    result = tail(args) if is_tail else self_band(args)
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}, indent=1))
    if args.json:
        write_json_atomic(args.json, result)
    return result


if __name__ == "__main__":
    main()
