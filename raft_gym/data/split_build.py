"""Building a frozen benchmark split (``raft-gym make-split``): :func:`build_split`, :func:`make_split`.

Slot j of (family f, type t) draws problem seeds from ``numpy.random.default_rng([seed, f, t, j])`` (indices
in SCENE_TYPES / PROBLEM_TYPES), one ``integers(2**62)`` per attempt, and keeps the first problem
``sample_problem(scene, type, seed)`` that meets the split's **definition** (:data:`raft_gym.data.splits.
DEFINITIONS`), both experts run with the problem seed as their seed. The paper's three test splits follow
upstream's ``gen_data.py``, the code that made the test sets the paper evaluates on:

* ``global`` (Global-Solvable, and ``mini``): the global expert joins start and goal (``GlobalExpert.plan``:
  an exact plan within its time limit, smoothed, timed, verified in pybullet); the hybrid expert is not run
  (:mod:`raft_gym.data.split_global`);
* ``hybrid`` (Hybrid-Solvable): the hybrid expert succeeds and the goal is revised to the pose it reached
  (hindsight goal revision, :func:`raft_gym.data.classify.revise_goal`); the global expert's outcome on the
  revised problem is classified and logged but is no condition;
* ``both`` (Both-Solvable): the hybrid expert succeeds and the global expert solves the revised problem.

The other expert is no condition of Global- / Hybrid-Solvable: the paper's own Table 1 has the hybrid planner
at 50.22 % on Global-Solvable and the global planner at 78.44 % on Hybrid-Solvable, impossible if those splits
held only problems that the other expert fails. The paper's prose ("… but not by the hybrid expert") reads as
the exclusive classes, kept as definitions ``global_only`` / ``hybrid_only`` (not bundled: with our experts
``hybrid_only`` has no candidates at all for some families and types, README.md). Classified definitions
(all but ``global``, :mod:`raft_gym.data.split_classified`) keep problems whose outcome
(:mod:`raft_gym.data.classify`: the hybrid expert runs first, on the sampled problem) is in
``ACCEPTED[definition]``; their builds run the global expert after a hybrid failure only for ``global_only``
(otherwise the outcome "hybrid_failed" decides the slot). A hybrid demo that ends outside a pocket / drawer
target volume counts as a hybrid failure.

Stored problems are the sampled ones (``global`` / ``global_only``) or their revisions. A slot's problem
does not depend on the counts, so with the same seed, definition and experts a smaller split is a subset of
a larger one (``mini`` ⊂ ``global_solvable`` v1, ``<name>_mini`` ⊂ ``<name>``) up to plans that run into a
time limit, whose outcome depends on the machine's speed.

Building is resumable through ``work_dir`` (:mod:`raft_gym.data.split_work`): the ``global`` rule logs
finished slots; the classified definitions log every classified problem, keyed by (family, type, problem
seed) and the two experts' settings, so builds with one work dir classify each problem once (a global_only
build again where an earlier build logged "hybrid_failed"; builds with the same seed share their problems'
seeds: slot j of every definition walks the same seed stream). Classification batches up to ``batch_size``
problems through the hybrid expert's batched controller (≈ 3× less tracking time for 4 than one at a time,
measured) and spreads batches over ``workers`` processes.
"""
from __future__ import annotations

import datetime
import os
import time
from collections.abc import Mapping
from pathlib import Path

from raft_gym import __version__
from raft_gym.data.classify import (DEFAULT_EXPERT, DEFAULT_HYBRID_EXPERT, global_settings, hybrid_settings,
                                    make_global_expert, make_hybrid_expert)
from raft_gym.data.split_classified import build_classified
from raft_gym.data.split_global import build_global
from raft_gym.data.split_work import SlotRun
from raft_gym.data.splits import DEFINITIONS, RECIPES, check_version, type_counts, write_split
from raft_gym.problems import PlanningProblem
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.sim.verifier import RULE_NAME, rule_fingerprint
from raft_gym.validate import check_choice, check_int

__all__ = ["MAX_ATTEMPTS", "CLASS_MAX_ATTEMPTS", "HYBRID_BATCH", "build_split", "make_split"]

MAX_ATTEMPTS = 20  # problems tried per slot, rule "global"
CLASS_MAX_ATTEMPTS = 1000  # problems tried per slot, classified definitions (the hybrid expert solves ≥ 39 % per
#                            family and type, measured; README.md)
HYBRID_BATCH = 8  # problems per batched hybrid-expert call


def _check_counts(counts) -> dict[str, int]:
    if not isinstance(counts, Mapping) or not counts:
        raise ValueError(f"counts must be a non-empty mapping scene type → number of problems, got {counts!r}")
    unknown = sorted(set(counts) - set(SCENE_TYPES))
    if unknown:
        raise ValueError(f"counts has unknown scene types {unknown}; valid: {list(SCENE_TYPES)}")
    out = {}
    for scene in SCENE_TYPES:
        if scene in counts:
            out[scene] = check_int(f"counts[{scene!r}]", counts[scene], 0)
    return out


def build_split(name: str, counts: Mapping[str, int] | None = None, seed: int | None = None, expert=None, *,
                definition: str | None = None, hybrid_expert=None, workers: int = 1, max_attempts: int | None = None,
                batch_size: int = HYBRID_BATCH, work_dir: str | os.PathLike | None = None,
                progress: bool = True) -> tuple[list[PlanningProblem], dict]:
    """Build split ``name`` (module docstring) → (problems, registry record without file / version / sha256).

    ``counts``, ``seed`` and ``definition`` default: the recipe of ``name`` (RECIPES); without a recipe
    ``counts`` is required, ``seed`` is 0 and ``definition`` is "global". ``expert``: a GlobalExpert, a dict of
    its settings, or None (DEFAULT_EXPERT); ``hybrid_expert`` likewise (HybridExpert, DEFAULT_HYBRID_EXPERT;
    the classified definitions only). With ``workers`` > 1 each worker builds its own experts from the
    settings. ``max_attempts`` problems per slot (default: the recipe's, else MAX_ATTEMPTS for "global",
    CLASS_MAX_ATTEMPTS for the classified definitions); ``batch_size`` problems per batched hybrid call.
    ``work_dir``: where finished slots ("global") or classified problems (the others) are logged as they
    complete, so that a killed build resumes (the log is keyed by the experts' settings, and for "global" the
    seed, so builds of other names or counts with those share it). A slot whose ``max_attempts`` attempts all
    fail raises RuntimeError: for "global" after all slots are done; for the classified definitions at once
    (the split cannot be completed; the message gives the definition's observed fraction per family and
    type), slots being filled family by family, slot index then type within one.
    Logged slots / classifications are kept for a rerun with a higher ``max_attempts``.
    """
    if not isinstance(name, str) or not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"split name must be a non-empty identifier-like string, got {name!r}")
    if counts is None:
        if name not in RECIPES:
            raise ValueError(f"split {name!r} has no recipe ({sorted(RECIPES)}); pass counts")
        counts = RECIPES[name]["counts"]
    counts = _check_counts(counts)
    if definition is None:
        definition = RECIPES[name]["definition"] if name in RECIPES else "global"
    check_choice("definition", definition, list(DEFINITIONS))
    if definition == "global" and hybrid_expert is not None:
        raise ValueError("definition 'global' uses the global expert only; hybrid_expert must be None")
    if max_attempts is None:
        max_attempts = RECIPES.get(name, {}).get("max_attempts") if definition == RECIPES.get(name, {}).get(
            "definition") else None
        max_attempts = max_attempts or (MAX_ATTEMPTS if definition == "global" else CLASS_MAX_ATTEMPTS)
    if seed is None:
        seed = RECIPES.get(name, {}).get("seed", 0)
    seed, workers = check_int("seed", seed, 0), check_int("workers", workers, 1)
    max_attempts, batch_size = check_int("max_attempts", max_attempts, 1), check_int("batch_size", batch_size, 1)
    settings = global_settings(DEFAULT_EXPERT if expert is None else expert)
    if expert is None or isinstance(expert, Mapping):
        expert = None if workers > 1 else make_global_expert(settings)
    hybrid = None
    if definition != "global":
        hybrid = hybrid_settings(DEFAULT_HYBRID_EXPERT if hybrid_expert is None else hybrid_expert)
        if hybrid_expert is None or isinstance(hybrid_expert, Mapping):
            hybrid_expert = None if workers > 1 else make_hybrid_expert(hybrid)
    slots = [(scene, kind, j) for scene, n in counts.items() for kind, m in type_counts(n).items() for j in range(m)]
    run = SlotRun(name, slots, seed, max_attempts, workers, progress)
    t0 = time.perf_counter()
    if definition == "global":
        items = build_global(run, settings, expert, work_dir)
    else:
        items = build_classified(run, definition, settings, hybrid, expert, hybrid_expert, batch_size, work_dir)
    empty = [tuple(i["key"]) for i in items if i["problem"] is None]
    if empty:
        raise RuntimeError(f"split {name!r}: {len(empty)} slot(s) found no {definition} problem in {max_attempts} "
                           f"attempts (first: {empty[:3]}); raise max_attempts or check the experts")
    problems = [PlanningProblem.from_dict(i["problem"]) for i in items]
    record = _record(name, counts, seed, settings, max_attempts, items, time.perf_counter() - t0, workers)
    record["definition"] = definition
    if hybrid is not None:
        record.update(hybrid_expert=hybrid, batch_size=batch_size)
    return problems, record


def _record(name, counts, seed, settings, max_attempts, items, wall_s, workers) -> dict:
    stats: dict = {}
    for i in items:
        scene, kind, _ = i["key"]
        acc = stats.setdefault(scene, {}).setdefault(kind, {"problems": 0, "attempts": 0, "seconds": 0.0,
                                                            "failures": {}})
        acc["problems"] += 1
        acc["attempts"] += i["attempts"]
        acc["seconds"] += i["seconds"]
        for reason, n in i["failures"].items():
            acc["failures"][reason] = acc["failures"].get(reason, 0) + n
        for cls, n in i.get("classes", {}).items():
            acc.setdefault("classes", {})[cls] = acc.get("classes", {}).get(cls, 0) + n
    attempts = sum(i["attempts"] for i in items)
    return {"description": RECIPES.get(name, {}).get("description", ""), "counts": counts,
            "type_counts": {s: type_counts(n) for s, n in counts.items()}, "num_problems": len(items),
            "seed": seed, "expert": settings, "max_attempts": max_attempts,
            "rule": {"name": RULE_NAME, "fingerprint": rule_fingerprint()},
            "built_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "creator": f"raft_gym {__version__}",
            "build": {"wall_s": wall_s, "workers": workers, "slot_cpu_s": sum(i["seconds"] for i in items),
                      "attempts": attempts, "solved_fraction": len(items) / attempts if attempts else None,
                      "by_family": stats}}


def make_split(name: str, counts: Mapping[str, int] | None = None, seed: int | None = None, expert=None, *,
               version: int | None = None, root: str | os.PathLike | None = None, **build_kwargs) -> Path:
    """:func:`build_split` then :func:`write_split`; returns the split file's path. ``version`` default: the
    recipe's (RECIPES), else 1; a version that cannot replace the registered one fails before building."""
    version = RECIPES.get(name, {}).get("version", 1) if version is None else version
    check_version(name, version, root)
    problems, record = build_split(name, counts, seed, expert, **build_kwargs)
    return write_split(name, problems, record, version=version, root=root)
