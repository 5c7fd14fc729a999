"""Markdown rows of ``raft-gym evaluate --json`` files: success [95 % CI], success (dense), per family, feasibility
and mean plan time per agent — the tables of docs/RESULTS.md.

    python scripts/results_table.py runs/eval/a.json [runs/eval/b.json ...] [--label-prefix]
"""
from __future__ import annotations

import argparse
import json
import sys

FAMILIES = ("tabletop", "cubby", "merged_cubby", "dresser")


def rows(path: str) -> list[str]:
    with open(path) as f:
        data = json.load(f)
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    args = parser.parse_args(argv)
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
