"""File arguments of the learning subcommands: checked before the work starts, a bad one reported in one line.

A subcommand checks every output path it was given before it spends minutes evaluating
(:func:`raft_gym.validate.check_output_file` / ``check_output_directory``: ValueError naming the option, the
path and what is wrong) and turns that, or an unusable input file (a checkpoint, a split: their loaders raise
a ValueError / OSError naming the file), into ``<prog>: error: <what is wrong>`` on stderr and exit status 2,
without a traceback (:func:`fail`).
"""
from __future__ import annotations

import argparse
from typing import NoReturn

__all__ = ["fail"]


def fail(parser: argparse.ArgumentParser, error: Exception | str) -> NoReturn:
    """Print ``<prog>: error: <error>`` (one line) to stderr and exit with status 2 (argparse's usage error)."""
    text = " ".join(str(error).split())
    parser.exit(2, f"{parser.prog}: error: {text}\n")
