"""Class fractions and build-cost estimates from a paper-split classification log (``make-split --work-dir``).

    .venv/bin/python scripts/split_class_stats.py data/splits_work            # its one classification log
    .venv/bin/python scripts/split_class_stats.py data/splits_work/split-classes-<tag>.jsonl

Reads the ``split-classes-<tag>.jsonl`` log of the work dir — or the log file given; a work dir holding logs of
several settings (tags) is refused, since their fractions do not mix — (one line per classified problem: key =
(family, type, seed), class, seconds of CPU) and prints, per scene family and problem type, how many problems fell in each
outcome of :data:`raft_gym.data.classify.CLASSES` (logs with the old class names are read as the new ones), the
hybrid expert's success rate (hybrid_only + both), the mean CPU seconds per classified problem, and for every
classified definition (:data:`raft_gym.data.splits.ACCEPTED`) the CPU hours a full build (FULL_COUNTS, thirds
of types) would need from scratch: Σ over (family, type) of slots / fraction × CPU s per problem (∞ where the
definition's outcomes were never seen). "hybrid_failed" problems (classified by a hybrid / both build, which
does not run the global expert after a hybrid failure) count as not global_only, so the global_only estimate
is an upper bound where they occur.
"""
from __future__ import annotations

import argparse
import json
import math
from collections import Counter, defaultdict
from pathlib import Path

from raft_gym.data.classify import CLASSES, LEGACY_CLASSES
from raft_gym.data.splits import ACCEPTED, FULL_COUNTS, type_counts
from raft_gym.problems import PROBLEM_TYPES

OUTCOMES = tuple(c for c in CLASSES if c != "unsampled")


def read_log(path: Path) -> list[dict]:
    """Every classified problem of one log (``path``, or the one log of the work dir ``path``), the last line of
    a key (as the builds read it: a global_only build appends the completed entry of a "hybrid_failed" one)."""
    files = [path] if path.is_file() else sorted(path.glob("split-classes-*.jsonl"))
    if not files:
        raise SystemExit(f"{path}: no split-classes-*.jsonl (a make-split --work-dir of a paper split)")
    if len(files) > 1:
        raise SystemExit(f"{path}: {len(files)} classification logs of different settings "
                         f"({', '.join(f.name for f in files)}): give one of them")
    rows = {}
    for n, line in enumerate(files[0].read_text().splitlines(), 1):
        if line.strip():
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise SystemExit(f"{files[0]}:{n}: not a JSON line ({err})") from None
            rows[tuple(row["key"])] = row
    return list(rows.values())


def stats(rows: list[dict]) -> dict:
    """{(family, type): {"classes": Counter, "n": int, "cpu_s": mean}} and per-split CPU-hour estimates."""
    groups: dict = defaultdict(lambda: {"classes": Counter(), "seconds": 0.0})
    for r in rows:
        if r["class"] == "unsampled":
            continue
        g = groups[tuple(r["key"][:2])]
        g["classes"][LEGACY_CLASSES.get(r["class"], r["class"])] += 1
        g["seconds"] += r["seconds"]
    for g in groups.values():
        g["n"] = sum(g["classes"].values())
        g["cpu_s"] = g["seconds"] / g["n"]
    hours = {}
    for definition, accepted in ACCEPTED.items():
        total = 0.0
        for family, n in FULL_COUNTS.items():
            for kind, slots in type_counts(n).items():
                g = groups.get((family, kind))
                frac = sum(g["classes"][c] for c in accepted) / g["n"] if g else 0.0
                total += math.inf if frac == 0 else slots / frac * g["cpu_s"]
        hours[definition] = total / 3600
    return {"groups": dict(groups), "hours": hours}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("log", type=Path, help="a split work dir holding one classification log, or the log")
    args = parser.parse_args(argv)
    out = stats(read_log(args.log))
    print("| family | type | classified | " + " | ".join(OUTCOMES) + " | hybrid success | CPU s / problem |")
    print("|" + "---|" * (5 + len(OUTCOMES)))
    for family in FULL_COUNTS:
        for kind in PROBLEM_TYPES:
            g = out["groups"].get((family, kind))
            if g is None:
                continue
            c, n = g["classes"], g["n"]
            hyb = (c["hybrid_only"] + c["both"]) / n
            cells = " | ".join(f"{c[k]} ({100 * c[k] / n:.0f} %)" for k in OUTCOMES)
            print(f"| {family} | {kind} | {n} | {cells} | {100 * hyb:.0f} % | {g['cpu_s']:.2f} |")
    print()
    for definition, h in out["hours"].items():
        print(f"{definition}: a full build from scratch ≈ {h:.1f} CPU h" if math.isfinite(h) else
              f"{definition}: some (family, type) never gave its outcomes: not estimable (infinite at these "
              f"fractions)")
    return out


if __name__ == "__main__":
    main()
