"""Build the bundled benchmark splits (a thin wrapper around ``raft-gym make-split``).

    .venv/bin/python scripts/make_splits.py mini --workers 2
    .venv/bin/python scripts/make_splits.py all --workers 2 --work-dir /tmp/raft_splits_work

``all`` builds every recipe in BUILD_ORDER (the minis before their full splits, so with a shared
``--work-dir`` a full build reuses its mini's slots; global_solvable_mini last, from global_solvable's log);
a killed build resumes where it stopped. The files and the registry land in raft_gym/data/splits/ (see its
README.md).
"""
from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: idle OpenMP workers must not spin

from raft_gym.cli import main  # noqa: E402

BUILD_ORDER = ("mini", "both_solvable_mini", "hybrid_solvable_mini", "both_solvable", "hybrid_solvable",
               "global_solvable", "global_solvable_mini")


def run(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("which", choices=(*BUILD_ORDER, "all"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work-dir", default="/tmp/raft_splits_work")
    args = parser.parse_args(argv)
    names = BUILD_ORDER if args.which == "all" else [args.which]
    for name in names:
        code = main(["make-split", name, "--workers", str(args.workers), "--work-dir", args.work_dir])
        if code:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(run())
