"""Markdown rows of ``raft-gym evaluate --json`` files: success [95 % CI], success (dense), per family, feasibility
and mean plan time per agent — the tables of docs/RESULTS.md; with ``--paired`` the paired comparison of two
runs on the same problems instead: per agent, problems solved by each, gained / lost, the exact McNemar p-value,
and the joint-limit and self-collision counts.

    python scripts/results_table.py runs/eval/a.json [runs/eval/b.json ...]
    python scripts/results_table.py --paired runs/eval/treated.json runs/eval/control.json
    python scripts/results_table.py runs/eval/sweep.json --within neurraft_Kx5_e8:neurraft_Kx5 neurraft_Kx1:neurraft_1x5

``--within`` pairs agents of one file (a test-time compute sweep: same problems, same observations).
"""
from __future__ import annotations

import argparse
import json
import sys

FAMILIES = ("tabletop", "cubby", "merged_cubby", "dresser")


def _read(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def rows(path: str) -> list[str]:
    data = _read(path)
    out = []
    for agent, entry in data["agents"].items():
        groups = entry["table"]["groups"]
        g = groups["overall"]
        lo, hi = g["success_pct_ci95"]
        dense = g.get("success_dense_pct")
        fam = " | ".join(f"{round(groups[f]['success_pct'] * groups[f]['num_problems'] / 100)}/{groups[f]['num_problems']}"
                         if f in groups else "–" for f in FAMILIES)
        times = [r["time"] for r in entry["records"] if r.get("time") is not None]
        time = f"{1e3 * sum(times) / len(times):.0f} ms" if times else "–"
        out.append(f"| {agent} | {g['success_pct']:.1f} [{lo:.1f}, {hi:.1f}] | "
                   f"{'–' if dense is None else f'{dense:.1f}'} | {fam} | {g['feasibility_pct']:.1f} | {time} |")
    return out


def _by_problem(path: str) -> dict[str, dict[int, dict]]:
    return {agent: {r["problem_index"]: r for r in entry["records"]} for agent, entry in _read(path)["agents"].items()}


def _compare(name: str, treated: dict[int, dict], control: dict[int, dict]) -> str:
    """One line: the paired comparison of two agents' records (problem_index → record) on the same problems."""
    from agents.eval_stats import mcnemar_exact

    if sorted(treated) != sorted(control):
        raise ValueError(f"{name}: the two runs do not hold the same problems")
    keys = sorted(treated)
    a, b = ([bool(runs[k]["success"]) for k in keys] for runs in (treated, control))
    gained, lost, p = mcnemar_exact([a], [b])
    counts = {key: tuple(sum(bool(runs[k][key]) for k in keys) for runs in (treated, control))
              for key in ("joint_limit_violation", "self_collision")}
    return (f"{name}: n = {len(keys)}, solved {sum(a)} vs {sum(b)} ({100 * (sum(a) - sum(b)) / len(keys):+.1f} "
            f"points), +{gained} / -{lost}, exact McNemar p = {p:.3f}; joint-limit violations "
            f"{counts['joint_limit_violation'][0]} vs {counts['joint_limit_violation'][1]}, self collisions "
            f"{counts['self_collision'][0]} vs {counts['self_collision'][1]}")


def paired_rows(treated_path: str, control_path: str) -> list[str]:
    """One line per agent of both files (an agent of one file only, e.g. a reference run once, is skipped): its
    paired comparison on the problems they share (all of them)."""
    treated, control = _by_problem(treated_path), _by_problem(control_path)
    shared = [agent for agent in treated if agent in control]
    if not shared:
        raise ValueError(f"the two files share no agent ({', '.join(treated)} vs {', '.join(control)})")
    for agent in shared:
        if sorted(treated[agent]) != sorted(control[agent]):
            raise ValueError(f"agent {agent!r}: the two files do not hold the same problems")
    return [_compare(agent, treated[agent], control[agent]) for agent in shared]


def within_rows(path: str, pairs: list[str]) -> list[str]:
    """One line per ``TREATED:CONTROL`` pair of agents of one file (e.g. a test-time compute sweep)."""
    runs = _by_problem(path)
    out = []
    for pair in pairs:
        names = pair.split(":")
        if len(names) != 2 or not all(names):
            raise ValueError(f"--within takes TREATED:CONTROL agent pairs, got {pair!r}")
        unknown = [n for n in names if n not in runs]
        if unknown:
            raise ValueError(f"{path}: no agent {unknown[0]!r} (agents: {', '.join(runs)})")
        out.append(_compare(f"{names[0]} vs {names[1]}", runs[names[0]], runs[names[1]]))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--paired", action="store_true", help="compare two files (treated, control) problem by problem")
    parser.add_argument("--within", nargs="+", metavar="TREATED:CONTROL",
                        help="compare pairs of agents of one file problem by problem (e.g. neurraft_Kx5_e8:neurraft_Kx5)")
    args = parser.parse_args(argv)
    if args.within:
        if args.paired or len(args.files) != 1:
            parser.error("--within takes exactly one file (and no --paired)")
        try:
            print("\n".join(within_rows(args.files[0], args.within)))
        except (OSError, KeyError, ValueError) as exc:
            print(f"results_table: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.paired:
        if len(args.files) != 2:
            parser.error("--paired takes exactly two files: treated and control")
        try:
            print("\n".join(paired_rows(*args.files)))
        except (OSError, KeyError, ValueError) as exc:
            print(f"results_table: {exc}", file=sys.stderr)
            return 2
        return 0
    print("| agent | success % [95 % CI] | success (dense) % | tabletop | cubby | merged | dresser | feasibility % | "
          "time / problem |")
    print("|---|---|---|---|---|---|---|---|---|")
    for path in args.files:
        try:
            print("\n".join(rows(path)))
        except (OSError, KeyError, ValueError) as exc:
            print(f"results_table: {path}: {exc}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
