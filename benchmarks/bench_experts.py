"""Global vs hybrid expert on the same sampled problems: solve rate, demos/s, SPARC and path length per family.

    .venv/bin/python benchmarks/bench_experts.py [--per-type 2] [--seed 0] [--json out.json]
                                                 [--families tabletop ...] [--problem-types neutral_start ...]
                                                 [--hybrid-only] [--controller '{"scene_margin": 0.0}']

Problems: ``sample_problem(family, problem_type, seed + i)`` for i < per_type, every family and problem type (or
those of ``--families`` / ``--problem-types``).
Global expert: ``GlobalExpert()`` defaults, one problem at a time (skipped with ``--hybrid-only``). Hybrid expert:
``HybridExpert()`` defaults with a ``FabricController(**CONTROLLER)`` (``--controller``: a JSON object of its
keyword arguments, default none), all problems of a family in one ``solve_batch`` (the controller runs them at
once). demos/s = accepted demos / wall seconds of the expert calls (one torch thread, problem sampling excluded). Smoothness and length of the accepted
demos, scored by ``BulletVerifier.evaluate`` (dt = 0.08 s as the benchmark): joint and EE SPARC (more negative =
less smooth), EE path length (m); the hybrid demo against its reached pose (hindsight goal), the global one
against the problem's goal.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from raft_gym.experts import GlobalExpert, HybridExpert
from raft_gym.experts.fabric_controller import FabricController
from raft_gym.problems import PROBLEM_TYPES, sample_problem
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.sim.verifier import BulletVerifier


def _scores(verifier: BulletVerifier, problem, traj, target) -> dict:
    verifier.set_scene(problem.obstacles)
    info = verifier.evaluate(traj, target)
    return {k: float(info[k]) for k in ("joint_sparc", "ee_sparc", "ee_path_length")}


def _summary(rows: list[dict], seconds: float) -> dict:
    ok = [r for r in rows if r is not None]
    mean = lambda k: float(np.mean([r[k] for r in ok])) if ok else None  # noqa: E731
    return {"problems": len(rows), "solved": len(ok), "solve_rate": len(ok) / len(rows) if rows else None,
            "demos_per_s": len(ok) / seconds if seconds > 0 else None, "seconds": seconds,
            "joint_sparc": mean("joint_sparc"), "ee_sparc": mean("ee_sparc"), "ee_path_length": mean("ee_path_length")}


def run(per_type: int, seed: int, families=SCENE_TYPES, problem_types=PROBLEM_TYPES, hybrid_only: bool = False,
        controller: dict | None = None) -> dict:
    torch.set_num_threads(1)
    glob, verifier = None if hybrid_only else GlobalExpert(), BulletVerifier()
    hybrid = HybridExpert(controller=FabricController(**(controller or {})))
    out = {}
    for family in families:
        problems = [sample_problem(family, kind, seed + i) for kind in problem_types for i in range(per_type)]
        t0 = time.perf_counter()
        g = [None] * len(problems) if hybrid_only else [glob.plan(p, seed=p.seed) for p in problems]
        g_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        h = hybrid.solve_batch(problems, seeds=[p.seed for p in problems])
        h_s = time.perf_counter() - t0
        g_rows = [None if r is None else _scores(verifier, p, r.trajectory, p.goal_pose) for p, r in zip(problems, g)]
        h_rows = [_scores(verifier, p, r.trajectory, r.reached_pose) if r.success else None
                  for p, r in zip(problems, h)]
        reasons: dict = {}
        for r in h:
            if not r.success:
                key = r.reason.split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
        entry = {"hybrid": {**_summary(h_rows, h_s), "failures": reasons}}
        if not hybrid_only:
            entry = {"global": _summary(g_rows, g_s), **entry,
                     "both": sum(a is not None and b is not None for a, b in zip(g_rows, h_rows))}
        out[family] = entry
    for expert in (glob, hybrid, verifier):
        if expert is not None:
            expert.close()
    return out


def _controller_settings(text: str) -> dict:
    try:
        settings = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"--controller must be a JSON object: {err}") from None
    if not isinstance(settings, dict):
        raise argparse.ArgumentTypeError(f"--controller must be a JSON object, got {text!r}")
    try:
        FabricController(**settings)  # unknown names / bad values fail here, before any planning
    except (TypeError, ValueError) as err:
        raise argparse.ArgumentTypeError(f"--controller: {err}") from None
    return settings


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--per-type", type=int, default=2, help="problems per (family, problem type)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--families", nargs="+", choices=SCENE_TYPES, default=list(SCENE_TYPES))
    parser.add_argument("--problem-types", nargs="+", choices=PROBLEM_TYPES, default=list(PROBLEM_TYPES))
    parser.add_argument("--hybrid-only", action="store_true", help="skip the global expert")
    parser.add_argument("--controller", type=_controller_settings, default={},
                        help="JSON object of FabricController keyword arguments for the hybrid expert")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    results = run(args.per_type, args.seed, args.families, args.problem_types, args.hybrid_only, args.controller)
    fmt = lambda x, f: "-" if x is None else format(x, f)  # noqa: E731
    print(f"{'family':13s} {'expert':7s} {'solved':>7s} {'demos/s':>8s} {'jSPARC':>7s} {'eeSPARC':>8s} {'EE m':>6s}")
    for family, res in results.items():
        for name in [n for n in ("global", "hybrid") if n in res]:
            r = res[name]
            print(f"{family:13s} {name:7s} {r['solved']:>3d}/{r['problems']:<3d} {fmt(r['demos_per_s'], '8.3f')} "
                  f"{fmt(r['joint_sparc'], '7.2f')} {fmt(r['ee_sparc'], '8.2f')} {fmt(r['ee_path_length'], '6.2f')}")
        both = f"both solved {res['both']}; " if "both" in res else ""
        print(f"{'':13s} {both}hybrid failures {res['hybrid']['failures']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return results


if __name__ == "__main__":
    main()
