"""What the study drivers share (``scripts/finetune_sweep.py``, ``scripts/data_scaling.py``): timing a run,
``raft-gym evaluate`` of a checkpoint into a JSON file, the per-problem outcomes of such a file, and the scalars
of a TensorBoard run directory.

Beside each evaluation JSON ``<name>.json`` (≈ 1.3 MB for 600 problems × 2 regimes) :func:`evaluate` writes its
outcomes file ``<name>.outcomes.json`` (:func:`outcomes_path`; the few KB the studies read: settings and, per
regime, problem index, success and violations). A study's outcomes and timing files are small enough to commit,
and a point whose outcomes file exists is not evaluated again, so a study on a new machine reuses them (to
evaluate a point again, delete both files).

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

from raft_gym.files import write_json_atomic

__all__ = ["REGIMES", "VIOLATIONS", "StudyError", "OneLineParser", "timed", "evaluate", "outcomes", "outcomes_path",
           "write_outcomes", "scalar_curve"]

#: the planner regimes every study evaluates
REGIMES = ("1x1", "Kx5")
#: the per-problem violation flags the studies report beside success
VIOLATIONS = ("joint_limit_violation", "self_collision")
_OUTCOMES_FORMAT = "raft-gym-study-outcomes"
_FIELDS = ("problem_index", "success", *VIOLATIONS)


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
    """``raft-gym evaluate`` of ``checkpoint`` at ``regimes`` into the JSON ``out`` and its outcomes file, unless
    one of them exists (in this process, pybullet verification, seed 0, candidates not checked: the studies read
    success and violations only; its report goes to ``out`` with the suffix .log)."""
    from agents.evaluate import main

    if outcomes_path(out).exists():
        return
    if out.exists():
        write_outcomes(out)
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
    write_outcomes(out)


def outcomes_path(out: Path) -> Path:
    """The outcomes file of the evaluation JSON ``out``: ``eval/n4000_s640000.json`` → ``….outcomes.json``."""
    return out.with_suffix(".outcomes.json")


def write_outcomes(out: Path) -> Path:
    """The outcomes file of the evaluation JSON ``out`` (module docstring), every regime of it."""
    doc = json.loads(out.read_text())
    regimes = {}
    for name, agent in doc["agents"].items():
        recs = sorted(agent["records"], key=lambda r: r["problem_index"])
        regimes[name.removeprefix("neurraft_")] = {k: [int(r[k]) for r in recs] for k in _FIELDS}
    settings = {k: doc["settings"][k] for k in ("checkpoint", "split", "stride", "num_problems")}
    path = outcomes_path(out)
    write_json_atomic(path, {"format": _OUTCOMES_FORMAT, "version": 1, "settings": settings, "regimes": regimes},
                      indent=None)   # one line: ~18 KB for 600 problems × 2 regimes
    return path


def outcomes(path: Path, expected: tuple | None = None, regimes=REGIMES) -> dict:
    """regime → {problem_index, success, joint_limit_violation, self_collision} arrays (by problem index) of an
    evaluation JSON, read from its outcomes file (written from the JSON first if missing); with ``expected`` =
    (split, stride, num_problems), checked to evaluate those problems."""
    compact = outcomes_path(path)
    if not compact.exists():
        if not path.exists():
            raise StudyError(f"{path} does not exist: run the eval step first")
        write_outcomes(path)
    doc = json.loads(compact.read_text())
    if doc.get("format") != _OUTCOMES_FORMAT or doc.get("version") != 1:
        raise StudyError(f"{compact}: not a {_OUTCOMES_FORMAT} v1 file")
    s = doc["settings"]
    if expected is not None and (s["split"], s["stride"], s["num_problems"]) != tuple(expected):
        raise StudyError(f"{path} evaluates split {s['split']} stride {s['stride']} num_problems {s['num_problems']}, "
                         "not the requested test problems: give the same --split / --stride / --num-problems or a "
                         "new --out")
    missing = [r for r in regimes if r not in doc["regimes"]]
    if missing:
        raise StudyError(f"{compact} has no regime {missing}: evaluate the checkpoint at {list(regimes)}")
    return {r: {k: np.array(v, dtype=int if k == "problem_index" else float) for k, v in doc["regimes"][r].items()}
            for r in regimes}


def scalar_curve(run: Path, tag_name: str) -> list[tuple[int, float]]:
    """(step, value) of a TensorBoard tag of a run dir (empty when the run never logged it)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag_name)] if tag_name in acc.Tags()["scalars"] else []
