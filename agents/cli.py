"""The ``raft-gym`` console script: the world's subcommands (:mod:`raft_gym.cli`) plus the learning ones.

``raft_gym`` never imports ``agents``, so the learning subcommands are added here, on top of the world's parser:

    raft-gym demo       the bundled checkpoint plans the bundled mini split (what ``make demo`` runs)
    raft-gym pretrain   flow-matching pretraining of the anchor model from a YAML config (resumable)
    raft-gym evaluate   a checkpoint's planner regimes and the reference planners on a split → Markdown / JSON
    raft-gym prefs      preference pairs for DPO: planner candidates ranked by their true signed clearance
    raft-gym finetune   DPO, reward-weighted regression or noisy-chain PPO from one config family

Each learning subcommand owns its arguments (``raft-gym pretrain --help``); this module only dispatches to the
``main(argv)`` of the module that implements it, imported on first use so ``raft-gym --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from raft_gym.cli import build_parser as build_world_parser
from raft_gym.robot.hd_model import HighDetailModelError

#: subcommand → (module with ``main(argv) -> int``, one-line help)
LEARNING_COMMANDS = {
    "demo": ("agents.demo", "the bundled NeurRAFT checkpoint planning the mini split: table, PNG, TensorBoard"),
    "pretrain": ("agents.train.pretrain", "flow-matching pretraining of the anchor model from a YAML config"),
    "evaluate": ("agents.evaluate", "planner regimes + reference planners on a split → Markdown / JSON / HDF5"),
    "prefs": ("agents.train.prefs", "preference pairs (winner / loser by true signed clearance) from a checkpoint"),
    "finetune": ("agents.train.finetune", "fine-tune a checkpoint with --method dpo | rwr | ppo (same tags, budgets)"),
}


def _subcommands(parser: argparse.ArgumentParser) -> argparse._SubParsersAction:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def build_parser() -> argparse.ArgumentParser:
    """The world's parser with the learning subcommands listed (their arguments are parsed by their module)."""
    parser = build_world_parser()
    sub = _subcommands(parser)
    for name, (_, text) in LEARNING_COMMANDS.items():
        sub.add_parser(name, help=text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        if argv and argv[0] in LEARNING_COMMANDS:
            module = importlib.import_module(LEARNING_COMMANDS[argv[0]][0])
            return module.main(argv[1:])
        args = build_parser().parse_args(argv)
        return args.func(args)
    except HighDetailModelError as e:  # an installation problem, not a bug: one line, no traceback
        print(f"raft-gym: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
