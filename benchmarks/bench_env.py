"""Speed of the planning env: steps/s of PlanningEnv and PlanningVectorEnv, and the signed-clearance rate inside
the vector env's step.

    .venv/bin/python benchmarks/bench_env.py [--threads 1] [--device cuda] [--json out.json] [--quick]

What is measured (one table row per env × num_envs × verify):

* problems: ``--num-problems`` (32) problems sampled once by ``sample_problems(seed=--seed)`` and saved to
  ``--problems`` (reused when that file exists); a vector env of n envs takes them in sequential split order,
  so the file is tiled (env i gets problem i mod 32);
* actions: the straight joint-space segment q_start → the problem's ``q_goal`` in ``num_anchors`` = 8 anchors
  (real trajectories; how they were chosen is outside the timing);
* reset: wall time of ``reset`` (problem set-up + the point-cloud observation: 2048 robot + 4096 obstacle points
  per env); step: wall time of ``step`` (pin, spline to 50 waypoints, scoring); rates = envs / median time over
  ``repeats`` calls after one warm-up. The single env is reset and stepped once per problem (``repeats`` times);
* clearance: inside every timed vector-env step, :func:`raft_gym.geometry.clearance.min_clearance` (the d_min
  both verify modes compute on the sphere model) is wrapped by a timer (CUDA synchronised): configurations/s
  = Σ (trajectories × waypoints) / Σ its time. Goal: ≥ 50k configurations/s;
* ``verify="bullet"`` loops one pybullet verifier over the envs (≈ 10–20 ms each on a CPU core), so its
  1024-env row takes tens of seconds: ``--skip-bullet-large`` skips bullet rows above 64 envs (said in the table).

Timings depend on the machine's load: the table header records the platform, torch threads and device.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: idle OpenMP workers must not spin

import numpy as np  # noqa: E402
import torch  # noqa: E402

import raft_gym.geometry.clearance as clearance  # noqa: E402
from raft_gym.envs import PlanningEnv, PlanningVectorEnv  # noqa: E402
from raft_gym.problems import load_problems, sample_problems, save_problems  # noqa: E402

CLEARANCE_GOAL = 50_000  # configurations/s
LARGE = 64  # bullet rows above this many envs are skipped by --skip-bullet-large


def problems_file(path: Path, num: int, seed: int) -> Path:
    """Sample ``num`` problems from ``seed`` into ``path`` unless it already holds that many."""
    if path.is_file() and len(load_problems(path)) == num:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    save_problems(path, sample_problems(num, seed=seed))
    return path


def straight_actions(problems, num_envs: int, num_anchors: int = 8) -> np.ndarray:
    """(num_envs, N, 7) segments q_start → q_goal of the tiled problems (env i ↔ problem i mod len)."""
    tiled = [problems[i % len(problems)] for i in range(num_envs)]
    s = np.linspace(0.0, 1.0, num_anchors)[None, :, None]
    q0, q1 = np.stack([p.q_start for p in tiled])[:, None], np.stack([p.q_goal for p in tiled])[:, None]
    return (q0 + s * (q1 - q0)).astype(np.float32)


class ClearanceTimer(contextlib.AbstractContextManager):
    """Wraps ``raft_gym.geometry.clearance.min_clearance`` (looked up at call time by the env's scoring) to
    accumulate its configurations (trajectories × waypoints) and wall time."""

    def __enter__(self):
        self.configs, self.seconds, self._original = 0, 0.0, clearance.min_clearance

        def timed(trajectory, *args, **kwargs):
            sync = torch.cuda.synchronize if trajectory.is_cuda else (lambda: None)
            sync()
            t0 = time.perf_counter()
            out = self._original(trajectory, *args, **kwargs)
            sync()
            self.seconds += time.perf_counter() - t0
            self.configs += trajectory.shape[0] * trajectory.shape[1]
            return out

        clearance.min_clearance = timed
        return self

    def __exit__(self, *exc):
        clearance.min_clearance = self._original
        return False

    @property
    def rate(self) -> float:
        if self.configs == 0:
            raise RuntimeError("the clearance timer saw no min_clearance call: the env no longer looks it up in "
                               "raft_gym.geometry.clearance at call time; update this benchmark")
        return self.configs / self.seconds


def bench_single(path: Path, verify: str, repeats: int) -> dict:
    """reset + step of one PlanningEnv, once per problem of the file, ``repeats`` problems (after a warm-up)."""
    problems = load_problems(path)
    env = PlanningEnv(split=path, verify=verify)
    env.reset(seed=0)
    env.step(straight_actions(problems, 1)[0])
    resets, steps = [], []
    for i in range(repeats):
        t0 = time.perf_counter()
        env.reset(options={"problem_index": i % len(problems)})
        t1 = time.perf_counter()
        env.step(straight_actions([problems[i % len(problems)]], 1)[0])
        steps.append(time.perf_counter() - t1)
        resets.append(t1 - t0)
    env.close()
    return {"env": "single", "num_envs": 1, "verify": verify, "repeats": repeats,
            "reset_s": statistics.median(resets), "step_s": statistics.median(steps)}


def bench_vector(path: Path, num_envs: int, verify: str, repeats: int, device: str) -> dict:
    """reset and step of a PlanningVectorEnv of ``num_envs`` tiled problems, with the clearance timer."""
    problems = load_problems(path)
    actions = straight_actions(problems, num_envs)
    env = PlanningVectorEnv(num_envs, device, split=path, verify=verify)
    env.reset(seed=0)
    env.step(actions)
    resets, steps = [], []
    with ClearanceTimer() as timer:
        for _ in range(repeats):
            t0 = time.perf_counter()
            env.reset(seed=0)
            t1 = time.perf_counter()
            env.step(actions)
            steps.append(time.perf_counter() - t1)
            resets.append(t1 - t0)
    env.close()
    return {"env": "vector", "num_envs": num_envs, "verify": verify, "repeats": repeats,
            "reset_s": statistics.median(resets), "step_s": statistics.median(steps), "clearance_configs_per_s": timer.rate,
            "clearance_share": timer.seconds / sum(steps)}


def run(args: argparse.Namespace) -> dict:
    sizes = [int(s) for s in args.sizes.split(",")]
    path = problems_file(Path(args.problems), args.num_problems, args.seed)
    rows = [bench_single(path, verify, args.repeats_single) for verify in ("spheres", "bullet")]
    for n in sizes:
        for verify in ("spheres", "bullet"):
            if verify == "bullet" and n > LARGE and args.skip_bullet_large:
                rows.append({"env": "vector", "num_envs": n, "verify": verify, "skipped": "--skip-bullet-large"})
                continue
            repeats = args.repeats if verify == "spheres" else max(1, args.repeats // 3)
            rows.append(bench_vector(path, n, verify, repeats, args.device))
    for r in rows:
        if "step_s" in r:
            r["steps_per_s"], r["resets_per_s"] = r["num_envs"] / r["step_s"], r["num_envs"] / r["reset_s"]
    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads(),
               "device": args.device}
    return {"machine": machine, "problems_file": str(path), "num_problems": args.num_problems, "seed": args.seed,
            "clearance_goal_configs_per_s": CLEARANCE_GOAL, "rows": rows}


def format_table(results: dict) -> str:
    m = results["machine"]
    lines = [f"device {m['device']}, torch {m['torch']}, {m['threads']} threads, {m['cpus']} CPUs, {m['processor']}; "
             f"{results['num_problems']} problems ({results['problems_file']}) tiled over the envs; "
             f"8 anchors → 50 waypoints", "",
             "| env | envs | verify | reset (ms) | resets/s | step (ms) | steps/s | clearance configs/s "
             "(share of step) |", "|---|---|---|---|---|---|---|---|"]
    for r in results["rows"]:
        head = f"| {r['env']} | {r['num_envs']} | {r['verify']} |"
        if "skipped" in r:
            lines.append(head + f" skipped ({r['skipped']}) | | | | |")
            continue
        rate = r.get("clearance_configs_per_s")
        clr = "–" if rate is None else (f"{rate:,.0f} ({100 * r['clearance_share']:.0f} %)"
                                        + ("" if rate >= CLEARANCE_GOAL else " below goal"))
        lines.append(head + f" {1e3 * r['reset_s']:.1f} | {r['resets_per_s']:,.1f} | {1e3 * r['step_s']:.1f} | "
                            f"{r['steps_per_s']:,.1f} | {clr} |")
    lines += ["", f"clearance goal: ≥ {CLEARANCE_GOAL:,} configurations/s (vector-env step, trajectories × "
                  f"waypoints / time inside min_clearance)"]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes (4 problems, 2 and 4 envs, 1 repeat)")
    p.add_argument("--sizes", default=None, help="comma-separated vector env sizes (default 64,1024; quick 2,4)")
    p.add_argument("--num-problems", type=int, default=None, help="problems sampled (default 32; quick 4)")
    p.add_argument("--problems", default=None, help="problems file, made once "
                   "(default runs/bench_env/problems_n{N}_seed{S}.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=None, help="timed vector steps, spheres (bullet: a third; "
                   "default 3; quick 1)")
    p.add_argument("--repeats-single", type=int, default=None, help="single-env problems timed (default 32; quick 2)")
    p.add_argument("--skip-bullet-large", action="store_true", help=f"skip bullet rows above {LARGE} envs")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = p.parse_args(argv)
    defaults = {"sizes": ("64,1024", "2,4"), "num_problems": (32, 4), "repeats": (3, 1), "repeats_single": (32, 2)}
    for key, (full, quick) in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, quick if args.quick else full)
    if args.problems is None:
        args.problems = f"runs/bench_env/problems_n{args.num_problems}_seed{args.seed}.json"
    for key in ("num_problems", "repeats", "repeats_single"):
        if getattr(args, key) < 1:
            p.error(f"--{key.replace('_', '-')} must be >= 1")
    if any(not s.strip().isdigit() or int(s) < 1 for s in args.sizes.split(",")):
        p.error(f"--sizes must be comma-separated positive ints, got {args.sizes!r}")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    previous = torch.get_num_threads()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        results = run(args)
    finally:
        torch.set_num_threads(previous)
    print(format_table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2), encoding="utf-8")
        print(f"wrote {args.json}")
    return results


if __name__ == "__main__":
    main()
