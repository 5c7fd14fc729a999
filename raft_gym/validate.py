"""Argument checks with one clear message each: ``ValueError("<name> must be <rule>, got <value!r>")``.

Every public entry point of raft-gym and agents checks its user-facing arguments with these, so that a bad
value fails at once, naming the argument, instead of deep inside torch or OMPL. Each returns the value
normalised (Python int / float), so ``self.n = check_int("n", n, 1)`` both checks and stores.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["check_int", "check_number", "check_positive", "check_fraction", "check_choice", "check_seed",
           "check_positive_numbers", "check_output_file", "check_output_directory", "check_input_directory"]


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_int(name: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """An integer (Python or numpy, not bool) in [minimum, maximum] (either bound optional)."""
    if not _is_int(value) or (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        bounds = " and ".join(s for s in (f">= {minimum}" if minimum is not None else "",
                                          f"<= {maximum}" if maximum is not None else "") if s)
        raise ValueError(f"{name} must be an int{' ' + bounds if bounds else ''}, got {value!r}")
    return int(value)


def check_number(name: str, value, minimum: float | None = None) -> float:
    """A finite real number (not bool), ≥ ``minimum`` when given."""
    if not _is_number(value) or not math.isfinite(value) or (minimum is not None and value < minimum):
        rule = f"a finite number >= {minimum:g}" if minimum is not None else "a finite number"
        raise ValueError(f"{name} must be {rule}, got {value!r}")
    return float(value)


def check_positive(name: str, value) -> float:
    """A finite real number > 0."""
    if not _is_number(value) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def check_positive_numbers(values: dict) -> None:
    """:func:`check_positive` on every (name → value) of ``values``, in order."""
    for name, value in values.items():
        check_positive(name, value)


def check_fraction(name: str, value, *, open_low: bool = True) -> float:
    """A number in (0, 1] (``open_low``) or [0, 1]."""
    ok = _is_number(value) and math.isfinite(value) and (0 < value if open_low else 0 <= value) and value <= 1
    if not ok:
        raise ValueError(f"{name} must be in {'(' if open_low else '['}0, 1], got {value!r}")
    return float(value)


def check_choice(name: str, value, allowed: Sequence):
    """One of ``allowed`` (same value and type: True is not 1, "1" is not 1)."""
    if not any(value is a or (value == a and type(value) is type(a)) for a in allowed):
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")
    return value


def check_seed(seed, name: str = "seed") -> int:
    """A seed: a non-negative integer (Python or numpy), as int."""
    if not _is_int(seed) or seed < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {seed!r}")
    return int(seed)


def _writable_parent(option: str, path: Path) -> None:
    """ValueError unless the nearest existing ancestor of ``path`` is a directory this process may write in."""
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"{option} {path}: {ancestor} is a file, not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: no permission to write in {ancestor}")


def check_output_file(option: str, path: str | os.PathLike) -> Path:
    """``path`` as a Path if a file can be written there (missing parents are made at write time); ValueError
    naming ``option`` if it is a directory or lies below a file or a read-only directory. Command-line tools
    check every output before they spend minutes on the work."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a directory, not a file")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{option} {path}: no permission to overwrite it")
    _writable_parent(option, path)
    return path


def check_output_directory(option: str, path: str | os.PathLike) -> Path:
    """``path`` as a Path if it is, or can be made, a writable directory; ValueError naming ``option`` otherwise."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path}: is a file, not a directory")
    if path.is_dir() and not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: no permission to write in it")
    _writable_parent(option, path)
    return path


def check_input_directory(option: str, path: str | os.PathLike) -> Path:
    """``path`` as a Path if it is an existing directory; ValueError naming ``option`` otherwise."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{option} {path}: no such directory")
    if not path.is_dir():
        raise ValueError(f"{option} {path}: is a file, not a directory")
    return path
