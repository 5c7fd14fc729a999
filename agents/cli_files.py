"""File arguments of the learning subcommands: checked before the work starts, a bad one reported in one line.

A subcommand checks every output path it was given before it spends minutes evaluating (:func:`output_file`,
:func:`output_directory`: ValueError naming the option, the path and what is wrong) and turns an unusable input
file (a checkpoint, a split: their loaders raise a ValueError / OSError naming the file) into
``<prog>: error: <what is wrong>`` on stderr and exit status 2, without a traceback (:func:`fail`).
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import NoReturn

__all__ = ["output_file", "output_directory", "fail"]


def _writable_parent(option: str, path: Path) -> None:
    """ValueError unless the nearest existing ancestor of ``path`` is a directory this process may write in."""
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"{option} {path}: {ancestor} is a file, not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: no permission to write in {ancestor}")


def output_file(option: str, path: str | os.PathLike) -> Path:
    """``path`` as a Path if a file can be written there (missing parents are created at write time);
    ValueError naming ``option`` if it is a directory or lies below a file or a read-only directory."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a directory, not a file")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{option} {path}: no permission to overwrite it")
    _writable_parent(option, path)
    return path


def output_directory(option: str, path: str | os.PathLike) -> Path:
    """``path`` as a Path if it is, or can be made, a writable directory; ValueError naming ``option`` if it is
    a file or lies below a file or a read-only directory."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path}: is a file, not a directory")
    if path.is_dir() and not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: no permission to write in it")
    _writable_parent(option, path)
    return path


def fail(parser: argparse.ArgumentParser, error: Exception | str) -> NoReturn:
    """Print ``<prog>: error: <error>`` (one line) to stderr and exit with status 2 (argparse's usage error)."""
    text = " ".join(str(error).split())
    parser.exit(2, f"{parser.prog}: error: {text}\n")
