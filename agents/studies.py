"""What the study drivers share (``scripts/finetune_sweep.py``, ``scripts/data_scaling.py``): timing a run,
``raft-gym evaluate`` of a checkpoint into a JSON file, the per-problem outcomes of such a file, and the scalars
of a TensorBoard run directory.

A driver's step is skipped when its output exists, so each helper that writes is "unless it exists"; every
failure is a :class:`StudyError` with a one-line message, which a driver prints as its one-line error.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

import numpy as np

__all__ = ["REGIMES", "VIOLATIONS", "StudyError", "OneLineParser", "timed", "evaluate", "outcomes", "scalar_curve"]

#: the planner regimes every study evaluates
REGIMES = ("1x1", "Kx5")
#: the per-problem violation flags the studies report beside success
VIOLATIONS = ("joint_limit_violation", "self_collision")


class StudyError(ValueError):
    """A study step cannot go on (its message is one line)."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose argument errors end the driver with one line, ``<prog without .py>: error: …``
    (the drivers' own error format), instead of argparse's usage block."""

    def error(self, message):
        raise SystemExit(f"{self.prog.removesuffix('.py')}: error: {message}")


def timed(fn, *args) -> dict:
    """Wall and CPU seconds (``time.process_time``: this process, every thread) of ``fn(*args)``; a ValueError
    or missing file of the library (a bad config, refused pairs) becomes a StudyError."""
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        fn(*args)
    except (ValueError, FileNotFoundError) as e:
        raise StudyError(f"{fn.__name__}: {e}") from None
    return {"wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}


def evaluate(checkpoint: Path | str, out: Path, split: str, stride: int = 1, num_problems: int | None = None,
             regimes=REGIMES) -> None:
    """``raft-gym evaluate`` of ``checkpoint`` at ``regimes`` into the JSON ``out`` unless it exists (in this
    process, pybullet verification, seed 0, candidates not checked: the studies read success and violations
    only; its report goes to ``out`` with the suffix .log)."""
    from agents.evaluate import main

    if out.exists():
        return
    argv = ["--checkpoint", str(checkpoint), "--split", split, "--stride", str(stride), "--regimes", ",".join(regimes),
            "--references", "none", "--threads", "1", "--quiet", "--candidates", "skip", "--json", str(out)]
    argv += ["--num-problems", str(num_problems)] if num_problems else []
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".log"), "a") as f, contextlib.redirect_stdout(f):
        try:
            code = main(argv)
        except SystemExit as e:   # its argument errors
            code = e.code
    if code:
        raise StudyError(f"raft-gym evaluate {' '.join(argv)} failed (exit {code})")


def outcomes(path: Path, expected: tuple | None = None, regimes=REGIMES) -> dict:
    """regime → {problem_index, success, joint_limit_violation, self_collision} arrays (by problem index) of an
    evaluation JSON; with ``expected`` = (split, stride, num_problems), checked to evaluate those problems."""
    if not path.exists():
        raise StudyError(f"{path} does not exist: run the eval step first")
    doc = json.loads(path.read_text())
    s = doc["settings"]
    if expected is not None and (s["split"], s["stride"], s["num_problems"]) != tuple(expected):
        raise StudyError(f"{path} evaluates split {s['split']} stride {s['stride']} num_problems {s['num_problems']}, "
                         "not the requested test problems: give the same --split / --stride / --num-problems or a "
                         "new --out")
    out = {}
    for regime in regimes:
        recs = sorted(doc["agents"][f"neurraft_{regime}"]["records"], key=lambda r: r["problem_index"])
        out[regime] = {k: np.array([r[k] for r in recs], dtype=int if k == "problem_index" else float)
                       for k in ("problem_index", "success", *VIOLATIONS)}
    return out


def scalar_curve(run: Path, tag_name: str) -> list[tuple[int, float]]:
    """(step, value) of a TensorBoard tag of a run dir (empty when the run never logged it)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag_name)] if tag_name in acc.Tags()["scalars"] else []
