"""Evaluate the reference agents (agents/baselines.py) in the vector env over a fixed set of problems.

    .venv/bin/python scripts/evaluate_baselines.py --num-problems 32 --seed 0 --verify bullet --json runs/baselines.json
    .venv/bin/python scripts/evaluate_baselines.py --split problems.json --agents straight,privileged,expert

1. Problems: a problems file (``--split``) or ``--num-problems`` sampled by ``raft_gym.problems.sample_problems``
   from ``--seed`` (mixed scenes and problem types) and saved (``--save-problems``) so a run can be repeated.
2. For each agent: :func:`agents.evaluate.evaluate` — one PlanningVectorEnv of ``--num-envs`` envs on that file,
   reset with the seed, then batches of problems in file order (``problem_index`` reset option; the last batch is
   padded by wrapping around and the padding's results are dropped); ``predict_action`` → ``step`` → one record
   per problem: the step's info (reward = ``min_clearance``) + scene_type / problem_type / problem_index +
   ``time`` (the agent's batch time divided by the batch size, s). ``raft-gym evaluate`` (agents/evaluate.py) is
   the benchmark's evaluation (planner regimes, point-cloud and privileged references, feasibility, HDF5).
3. ``raft_gym.metrics.summarize`` per agent, printed as Markdown (overall, per scene, per problem type), a
   one-line-per-agent comparison, and ``--json``: {"problems_file", "args", "agents": {name: {"mean_reward",
   "table", "records"}}}.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: idle OpenMP workers must not spin

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents.baselines import AGENTS, PrivilegedIKAgent  # noqa: E402
from agents.evaluate import evaluate as evaluate_agents  # noqa: E402
from raft_gym.engine import VERIFY_MODES, resolve_split  # noqa: E402
from raft_gym.metrics import summarize  # noqa: E402
from raft_gym.problems import sample_problems, save_problems  # noqa: E402


@dataclass
class Args:
    split: str | None = None
    """problems file (raft_gym.problems.save_problems); None: sample --num-problems from --seed"""
    num_problems: int = 32
    seed: int = 0
    """seed of the problem sampling, of the env's observations and of the agents"""
    save_problems: str | None = None
    """where sampled problems are written (default runs/baselines/problems_n{N}_seed{S}.json)"""
    num_envs: int = 8
    verify: str = "bullet"
    agents: str = "random,straight,privileged,expert"
    num_anchors: int = 8
    num_waypoints: int = 50
    device: str = "cpu"
    threads: int = 1
    """torch threads (1 is fastest on a shared CPU)"""
    json: str | None = None


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for name, default in asdict(Args()).items():
        kind = int if name in ("num_problems", "seed", "num_envs", "num_anchors", "num_waypoints", "threads") else str
        choices = VERIFY_MODES if name == "verify" else None
        parser.add_argument("--" + name.replace("_", "-"), type=kind, default=default, choices=choices)
    args = Args(**vars(parser.parse_args(argv)))
    names = [a for a in args.agents.split(",") if a]
    unknown = [a for a in names if a not in AGENTS]
    if not names or unknown:
        parser.error(f"--agents must list some of {list(AGENTS)}, got {args.agents!r}")
    if args.num_problems < 1 or args.num_envs < 1 or args.threads < 1:
        parser.error("--num-problems, --num-envs and --threads must be >= 1")
    return args


def problems_file(args: Args) -> Path:
    """The split to evaluate: --split (a bundled name such as "mini", or a problems file), or freshly sampled
    problems saved for repeatability."""
    if args.split is not None:
        return resolve_split(args.split)
    path = Path(args.save_problems or f"runs/baselines/problems_n{args.num_problems}_seed{args.seed}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    print(f"sampling {args.num_problems} problems (seed {args.seed}) → {path}", file=sys.stderr)
    save_problems(path, sample_problems(args.num_problems, seed=args.seed))
    return path


def evaluate(agent_name: str, path: Path, args: Args) -> list[dict]:
    """One record per problem of ``path`` for one agent (module doc, step 2): the loop of
    :func:`agents.evaluate.evaluate`, without its ``agent`` name and ``arrays``."""
    cls = AGENTS[agent_name]
    kwargs = {"num_waypoints": args.num_waypoints} if cls is PrivilegedIKAgent else {}
    agent = cls(args.num_anchors, args.seed, **kwargs)  # privileged agents get the env's problems per batch
    records = evaluate_agents({agent_name: agent}, path, args.num_envs, args.device, args.seed, args.verify,
                              args.num_anchors, num_waypoints=args.num_waypoints)
    return [{k: v for k, v in r.items() if k not in ("agent", "arrays")} for r in records]


def comparison(results: dict[str, list[dict]]) -> str:
    """One Markdown row per agent: the headline numbers."""
    lines = ["| agent | problems | mean reward d_min (cm) | success % | success (robometrics) % | env collision % | "
             "self collision % | joint-limit % | position error mean (cm) | agent time / problem (ms) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, recs in results.items():
        mean = lambda key: float(np.mean([r[key] for r in recs]))  # noqa: E731
        lines.append(f"| {name} | {len(recs)} | {100 * mean('reward'):+.2f} | {100 * mean('success'):.1f} | "
                     f"{100 * mean('success_robometrics'):.1f} | {100 * mean('collision'):.1f} | "
                     f"{100 * mean('self_collision'):.1f} | {100 * mean('joint_limit_violation'):.1f} | "
                     f"{100 * mean('position_error'):.2f} | {1e3 * mean('time'):.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    path = problems_file(args)

    results = {name: evaluate(name, path, args) for name in args.agents.split(",") if name}

    out = {"problems_file": str(path), "args": asdict(args), "agents": {}}
    for name, records in results.items():
        table = summarize(records)
        singles = [g for g, sel in table.filters.items() if len(sel) <= 1]
        print(f"\n## {name} (verify={args.verify}, {len(records)} problems)\n")
        print(table.to_markdown(singles))
        out["agents"][name] = {"mean_reward": float(np.mean([r["reward"] for r in records])),
                               "table": table.to_dict(), "records": records}
    print(f"\n## comparison (verify={args.verify})\n")
    print(comparison(results))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2, ensure_ascii=False), encoding="utf-8")
    return out


if __name__ == "__main__":
    main()
