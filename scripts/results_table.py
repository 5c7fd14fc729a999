"""Markdown rows of ``raft-gym evaluate --json`` files: success [95 % CI], success (dense), per family, feasibility
and mean plan time per agent — the tables of docs/RESULTS.md; with ``--paired`` the paired comparison of two
runs on the same problems instead: per agent, problems solved by each, gained / lost, the exact McNemar p-value,
and the joint-limit and self-collision counts.

    python scripts/results_table.py runs/eval/a.json [runs/eval/b.json ...]
    python scripts/results_table.py --paired runs/eval/treated.json runs/eval/control.json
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


def paired_rows(treated_path: str, control_path: str) -> list[str]:
    """One line per agent of both files: its paired comparison on the problems they share (all of them)."""
    from agents.eval_stats import mcnemar_exact

    treated, control = ({agent: {r["problem_index"]: r for r in entry["records"]}
                         for agent, entry in _read(p)["agents"].items()} for p in (treated_path, control_path))
    out = []
    for agent in treated:
        if agent not in control or sorted(treated[agent]) != sorted(control[agent]):
            raise ValueError(f"agent {agent!r}: the two files do not hold the same problems")
        keys = sorted(treated[agent])
        a, b = ([bool(runs[agent][k]["success"]) for k in keys] for runs in (treated, control))
        gained, lost, p = mcnemar_exact([a], [b])
        counts = {key: tuple(sum(bool(runs[agent][k][key]) for k in keys) for runs in (treated, control))
                  for key in ("joint_limit_violation", "self_collision")}
        out.append(f"{agent}: n = {len(keys)}, solved {sum(a)} vs {sum(b)} ({100 * (sum(a) - sum(b)) / len(keys):+.1f} "
                   f"points), +{gained} / -{lost}, exact McNemar p = {p:.3f}; joint-limit violations "
                   f"{counts['joint_limit_violation'][0]} vs {counts['joint_limit_violation'][1]}, self collisions "
                   f"{counts['self_collision'][0]} vs {counts['self_collision'][1]}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--paired", action="store_true", help="compare two files (treated, control) problem by problem")
    args = parser.parse_args(argv)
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
