"""``raft-gym prefs``: build the clearance preference pairs a fine-tuning config describes (its base checkpoint, data,
problems subset, ``prefs`` section, ``num_steps``, ``env`` and ``seed``) into ``prefs.dir``; the pass itself is
:func:`agents.train.pairs.build_preferences` (resumable)."""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from agents.train.common import add_run_arguments
from agents.train.finetune import load_config
from agents.train.pairs import PrefsConfig, build_preferences

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="raft-gym prefs", description=(
        "Build clearance preference pairs for DPO from a fine-tuning config (configs/finetune/): its base "
        "checkpoint, data, problems subset and prefs section. Resumes an interrupted pass."))
    p.add_argument("--config", required=True, help="fine-tuning YAML (may 'extends:' another)")
    add_run_arguments(p, "prefs.samples=8")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = load_config(args.config, [*args.overrides, *([f"device={args.device}"] if args.device else [])])
        manifest = build_preferences(PrefsConfig.from_finetune(cfg), progress=args.progress)
    except ValueError as e:
        print(f"raft-gym prefs: error: {e}", file=sys.stderr)
        return 2
    t = manifest["totals"]
    print(f"{t['pairs']} pairs from {t['contexts']} contexts ({t['dropped_small_gap']} without a pair above the "
          f"margin), {t['reward_evals']} reward evaluations; regimes {t['regimes']}; in {cfg.prefs['dir']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
