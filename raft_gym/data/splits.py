"""Frozen benchmark splits: problem sets classified by the experts, versioned, checksummed, loadable by name.

A split holds ``counts[scene type]`` problems per scene family, in SCENE_TYPES order, then problem-type order
(task_oriented, neutral_start, neutral_goal), then slot order. Problem types per family of n problems
(:func:`type_counts`): ⌊n/3⌋ neutral_start, ⌊n/3⌋ neutral_goal and the rest task_oriented — thirds, with
equal numbers of neutral starts and goals as upstream's neutral test files (benchmark spec §4.2).

Slot j of (family f, type t) draws problem seeds from ``numpy.random.default_rng([seed, f, t, j])`` (indices
in SCENE_TYPES / PROBLEM_TYPES), one ``integers(2**62)`` per attempt, and keeps the first problem
``sample_problem(scene, type, seed)`` that meets the split's **definition** (DEFINITIONS), both experts run
with the problem seed as their seed. The paper's three test splits (NeurRAFT §V, MπNets' test sets, spec §4.2)
follow upstream's ``gen_data.py``, the code that made the test sets the paper evaluates on:

* ``global`` (Global-Solvable, and ``mini``): the global expert joins start and goal (``GlobalExpert.plan``:
  an exact plan within its time limit, smoothed, timed, verified in pybullet); the hybrid expert is not run;
* ``hybrid`` (Hybrid-Solvable): the hybrid expert succeeds and the goal is revised to the pose it reached
  (hindsight goal revision, :func:`revise_goal`); the global expert's outcome on the revised problem is
  classified and logged but is no condition;
* ``both`` (Both-Solvable): the hybrid expert succeeds and the global expert solves the revised problem.

The other expert is no condition of Global- / Hybrid-Solvable: the paper's own Table 1 has the hybrid planner
at 50.22 % on Global-Solvable and the global planner at 78.44 % on Hybrid-Solvable, impossible if those splits
held only problems that the other expert fails. The paper's prose ("… but not by the hybrid expert") reads as
the exclusive classes, kept as definitions ``global_only`` / ``hybrid_only`` (not bundled: with our experts
``hybrid_only`` has no candidates at all for some families and types, README.md). Classified definitions
(all but ``global``) keep problems whose outcome (:mod:`raft_gym.data.classify`: the hybrid expert runs first,
on the sampled problem) is in ``ACCEPTED[definition]``; their builds run the global expert after a
hybrid failure only for ``global_only`` (otherwise the outcome "hybrid_failed" decides the slot). A hybrid demo
that ends outside a pocket / drawer target volume counts as a hybrid failure. Each paper split has its own
``seed`` (RECIPES), so the three never share a sampled problem.

Stored problems are the sampled ones (``global`` / ``global_only``) or their revisions. A slot's problem
does not depend on the counts, so with the same seed, definition and experts a smaller split is a subset of
a larger one (``mini`` ⊂ ``global_solvable`` v1, ``<name>_mini`` ⊂ ``<name>``) up to plans that run into a
time limit, whose outcome depends on the machine's speed.

Building (:func:`build_split`) is resumable through ``work_dir``: the ``global`` rule logs finished slots; the
classified definitions log every classified problem, keyed by (family, type, problem seed) and the two experts'
settings, so builds with one work dir classify each problem once (a global_only build again where an earlier
build logged "hybrid_failed"; builds with the same seed share their
problems' seeds: slot j of every definition walks the same seed stream). Classification batches up to
``batch_size`` problems through the hybrid expert's batched controller (≈ 3× less tracking time for 4 than
one at a time, measured) and spreads batches over ``workers`` processes.

Storage: ``<root>/<name>.json.gz`` (:func:`raft_gym.problems.save_problems`) and the registry
``<root>/index.json``: per name the file, ``version``, ``sha256`` of the canonical JSON (:func:`checksum`),
counts, seed, definition, expert settings and build statistics. :func:`load_split` recomputes the checksum and
refuses a file that does not match. The bundled root is ``raft_gym/data/splits/``. Names with a recipe
(RECIPES) that are not built yet are listed by :func:`defined_splits`; loading one raises a ValueError that
names the build command.
"""
from __future__ import annotations

import datetime
import gzip
import hashlib
import json
import os
import queue
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from raft_gym import __version__
from raft_gym.data.generate import _init_worker, worker_pool, write_json_atomic
from raft_gym.data.classify import (CLASSES, DEFAULT_EXPERT, DEFAULT_HYBRID_EXPERT, LEGACY_CLASSES, Classification,
                                    classify_problems, global_settings, hybrid_settings, make_global_expert,
                                    make_hybrid_expert, revise_goal)
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, load_problems, sample_problem, save_problems
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.sim.verifier import RULE_NAME, rule_fingerprint

__all__ = ["SPLITS_DIR", "INDEX_NAME", "FULL_COUNTS", "MINI_COUNTS", "DEFINITIONS", "CLASSES", "ACCEPTED",
           "LEGACY_CLASSES", "PAPER_SPLITS", "RECIPES",
           "DEFAULT_EXPERT", "DEFAULT_HYBRID_EXPERT", "type_counts", "checksum", "revise_goal", "Classification",
           "classify_problems", "build_split", "write_split", "make_split", "available_splits", "defined_splits",
           "split_info", "split_path", "load_split", "BundledSplits"]

SPLITS_DIR = Path(__file__).resolve().parent / "splits"
INDEX_NAME = "index.json"
INDEX_FORMAT = "raft_gym.splits"
FULL_COUNTS = {"tabletop": 600, "cubby": 300, "merged_cubby": 300, "dresser": 600}
MINI_COUNTS = {"tabletop": 20, "cubby": 10, "merged_cubby": 10, "dresser": 20}
#: the rules a split's problems meet (module docstring)
DEFINITIONS = {
    "global": "the global expert solves it",
    "hybrid": "the hybrid expert solves it (goal revised to the pose it reached)",
    "both": "the hybrid expert solves it (goal revised to the pose it reached) and the global expert solves the "
            "revised problem",
    "global_only": "the global expert solves it and the hybrid expert does not",
    "hybrid_only": "the hybrid expert solves it (goal revised to the pose it reached) and the global expert fails "
                   "on the revised problem",
}
#: the outcomes a classified definition keeps
ACCEPTED = {"hybrid": ("hybrid_only", "both"), "both": ("both",), "global_only": ("global_only",),
            "hybrid_only": ("hybrid_only",)}
MAX_ATTEMPTS = 20  # problems tried per slot, rule "global"
CLASS_MAX_ATTEMPTS = 1000  # problems tried per slot, classified definitions (the hybrid expert solves ≥ 39 % per
#                            family and type, measured; README.md)
RARE_MAX_ATTEMPTS = 3000  # problems tried per slot, hybrid_only (0 of 571 in some family and type: README.md)


def _recipe(counts, definition, version, seed, description):
    out = {"counts": counts, "definition": definition, "version": version, "seed": seed, "description": description}
    if definition == "hybrid_only":
        out["max_attempts"] = RARE_MAX_ATTEMPTS
    return out


#: the paper splits: definition, seed (one per split, so they share no sampled problem), version of the next build
PAPER_SPLITS = {"global_solvable": ("global", 1, 3), "hybrid_solvable": ("hybrid", 2, 2),
                "both_solvable": ("both", 0, 2)}
#: the named splits: counts, definition, version of the next build, seed, description, problems tried per slot
#: (default experts)
RECIPES = {
    "mini": _recipe(MINI_COUNTS, "global", 2, 0, "60 problems of the global definition, seed 0 (the "
                                                 "first slots of that stream), for CI and the demo"),
    **{name: _recipe(FULL_COUNTS, d, version, seed, f"1,800 problems (upstream's test-set sizes): {DEFINITIONS[d]}")
       for name, (d, seed, version) in PAPER_SPLITS.items()},
    **{f"{name}_mini": _recipe(MINI_COUNTS, d, version, seed, f"60 problems, the first slots of {name}: "
                                                             f"{DEFINITIONS[d]}")
       for name, (d, seed, version) in PAPER_SPLITS.items()},
}
HYBRID_BATCH = 8  # problems per batched hybrid-expert call


def type_counts(n: int) -> dict[str, int]:
    """Problems per type for a family of ``n``: ⌊n/3⌋ neutral_start and neutral_goal, the rest task_oriented."""
    third = n // 3
    return {"task_oriented": n - 2 * third, "neutral_start": third, "neutral_goal": third}


def _canonical(problems: Sequence) -> bytes:
    dicts = [p.to_dict() if isinstance(p, PlanningProblem) else p for p in problems]
    return json.dumps(dicts, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=True).encode("ascii")


def checksum(problems: Sequence) -> str:
    """SHA-256 (hex) of the canonical JSON of the problems: their ``to_dict`` list (or the dicts themselves, as
    stored in a file) with sorted keys and no whitespace, independent of gzip headers and key order.

    Loading verifies the stored dicts, not re-created objects: constructing a primitive renormalises its
    quaternion, which can move the last bit, so ``from_dict`` then ``to_dict`` is not always bit-identical."""
    return hashlib.sha256(_canonical(problems)).hexdigest()


def _stored_dicts(path: Path) -> list:
    """The problem dicts exactly as stored in a problems file (gzip or plain JSON)."""
    raw = path.read_bytes()
    data = json.loads((gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw).decode("utf-8"))
    return data["problems"]


def _check_counts(counts) -> dict[str, int]:
    if not isinstance(counts, Mapping) or not counts:
        raise ValueError(f"counts must be a non-empty mapping scene type → number of problems, got {counts!r}")
    unknown = sorted(set(counts) - set(SCENE_TYPES))
    if unknown:
        raise ValueError(f"counts has unknown scene types {unknown}; valid: {list(SCENE_TYPES)}")
    out = {}
    for scene in SCENE_TYPES:
        if scene in counts:
            n = counts[scene]
            if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
                raise ValueError(f"counts[{scene!r}] must be an int >= 0, got {n!r}")
            out[scene] = int(n)
    return out


# ---------------------------------------------------------------------------------------------- building
_EXPERTS: dict = {}


def _init_split_worker(settings: dict, hybrid: dict | None = None) -> None:
    _init_worker(None)
    _EXPERTS["expert"] = make_global_expert(settings)
    if hybrid is not None:
        _EXPERTS["hybrid"] = make_hybrid_expert(hybrid)


def _slot(args) -> dict:
    """Fill one slot of rule "global" (module docstring) → {key, problem (dict or None), attempts, seconds,
    failures}."""
    expert = args.get("expert") or _EXPERTS["expert"]
    scene, kind, j, seed0, max_attempts = args["scene"], args["kind"], args["j"], args["seed"], args["max_attempts"]
    rng = np.random.default_rng([seed0, SCENE_TYPES.index(scene), PROBLEM_TYPES.index(kind), j])
    t0, failures = time.perf_counter(), {}
    for attempt in range(1, max_attempts + 1):
        seed = int(rng.integers(2**62))
        try:
            problem = sample_problem(scene, kind, seed)
        except RuntimeError:
            failures["sampling"] = failures.get("sampling", 0) + 1
            continue
        if expert.plan(problem, seed=seed) is not None:
            return {"key": [scene, kind, j], "problem": problem.to_dict(), "attempts": attempt,
                    "max_attempts": max_attempts, "seconds": time.perf_counter() - t0, "failures": failures}
        reason = expert.last_result.reason or "expert failed"
        failures[reason] = failures.get(reason, 0) + 1
    return {"key": [scene, kind, j], "problem": None, "attempts": max_attempts, "max_attempts": max_attempts,
            "seconds": time.perf_counter() - t0, "failures": failures}


def _classify_batch(args) -> list[dict]:
    """Sample and classify the problems ``args["items"]`` ([scene, kind, problem seed] each, + [hybrid failure
    reason, its CPU seconds] where a "hybrid_failed" entry is completed; the global expert after a hybrid
    failure iff ``args["global_after_failure"]``) → class-log entries {key, class, q_reached, hybrid, global,
    seconds, sha256} plus ``problem`` (the dict a split stores)."""
    glob = args.get("expert") or _EXPERTS["expert"]
    hyb = args.get("hybrid") or _EXPERTS["hybrid"]
    entries, sampled, failures = [], [], []
    for scene, kind, seed, *known in args["items"]:
        t = time.process_time()
        try:
            sampled.append((len(entries), sample_problem(scene, kind, seed)))
            failures.append(known[0] if known else None)
        except RuntimeError:
            pass
        entries.append({"key": [scene, kind, seed], "class": "unsampled", "q_reached": None, "hybrid": None,
                        "global": None, "seconds": time.process_time() - t + (known[1] if known else 0.0),
                        "sha256": None, "problem": None})
    if sampled:
        classified = classify_problems([p for _, p in sampled], glob, hyb, hybrid_failures=failures,
                                       global_after_failure=args["global_after_failure"])
        for (i, _), c in zip(sampled, classified):
            d = c.problem.to_dict()
            entries[i].update({"class": c.outcome, "hybrid": c.hybrid_reason, "global": c.global_reason,
                               "q_reached": None if c.q_reached is None else c.q_reached.tolist(),
                               "seconds": entries[i]["seconds"] + c.seconds, "sha256": checksum([d]), "problem": d})
    return entries


def _work_log(work_dir, kind: str, payload) -> Path | None:
    if work_dir is None:
        return None
    payload = [rule_fingerprint(), payload]  # a log judged under other rule geometry is never reused
    tag = hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]
    os.makedirs(work_dir, exist_ok=True)
    return Path(work_dir) / f"split-{kind}-{tag}.jsonl"


def _read_jsonl(path: Path | None) -> list:
    """The lines of a log as JSON values; a line cut short by a kill is ignored."""
    out = []
    if path is not None and path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def _read_slot_log(path: Path | None, max_attempts: int) -> dict:
    """Slots of a slot log whose outcome holds for ``max_attempts`` (solved within it, or failed with at least
    as many attempts)."""
    done = {}
    for item in _read_jsonl(path):
        solved = item["problem"] is not None
        if (solved and item["attempts"] <= max_attempts) or (not solved and item["max_attempts"] >= max_attempts):
            done[tuple(item["key"])] = item
    return done


def _check_int(label: str, value, lo: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{label} must be an int >= {lo}, got {value!r}")
    return int(value)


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
    if definition not in DEFINITIONS:
        raise ValueError(f"definition must be one of {list(DEFINITIONS)}, got {definition!r}")
    if definition == "global" and hybrid_expert is not None:
        raise ValueError("definition 'global' uses the global expert only; hybrid_expert must be None")
    if max_attempts is None:
        max_attempts = RECIPES.get(name, {}).get("max_attempts") if definition == RECIPES.get(name, {}).get(
            "definition") else None
        max_attempts = max_attempts or (MAX_ATTEMPTS if definition == "global" else CLASS_MAX_ATTEMPTS)
    if seed is None:
        seed = RECIPES.get(name, {}).get("seed", 0)
    seed, workers = _check_int("seed", seed, 0), _check_int("workers", workers, 1)
    max_attempts, batch_size = _check_int("max_attempts", max_attempts, 1), _check_int("batch_size", batch_size, 1)
    settings = global_settings(DEFAULT_EXPERT if expert is None else expert)
    if expert is None or isinstance(expert, Mapping):
        expert = None if workers > 1 else make_global_expert(settings)
    hybrid = None
    if definition != "global":
        hybrid = hybrid_settings(DEFAULT_HYBRID_EXPERT if hybrid_expert is None else hybrid_expert)
        if hybrid_expert is None or isinstance(hybrid_expert, Mapping):
            hybrid_expert = None if workers > 1 else make_hybrid_expert(hybrid)
    slots = [(scene, kind, j) for scene, n in counts.items() for kind, m in type_counts(n).items() for j in range(m)]
    run = _SlotRun(name, slots, seed, max_attempts, workers, progress)
    t0 = time.perf_counter()
    if definition == "global":
        items = _build_global(run, settings, expert, work_dir)
    else:
        items = _build_classified(run, definition, settings, hybrid, expert, hybrid_expert, batch_size, work_dir)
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


@dataclass
class _SlotRun:
    name: str
    slots: list
    seed: int
    max_attempts: int
    workers: int
    progress: bool

    def bar(self, initial: int):
        from tqdm import tqdm

        return tqdm(total=len(self.slots), initial=initial, unit="problem", desc=f"split {self.name}",
                    disable=not self.progress, dynamic_ncols=True)


def _one_thread():
    """Context: torch on one thread in this process (the workers of a pool start with one)."""
    import contextlib

    import torch

    @contextlib.contextmanager
    def scope():
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(threads)

    return scope()


def _build_global(run: _SlotRun, settings: dict, expert, work_dir) -> list[dict]:
    """Slots of rule "global", one task per slot, logged per slot."""
    log_path = _work_log(work_dir, "slots", [run.seed, settings])
    done = _read_slot_log(log_path, run.max_attempts)
    todo = [{"scene": s, "kind": k, "j": j, "seed": run.seed, "max_attempts": run.max_attempts}
            for s, k, j in run.slots if (s, k, j) not in done]
    bar = run.bar(len(run.slots) - len(todo))
    log = open(log_path, "a", encoding="utf-8") if log_path is not None else None
    try:
        def record(item: dict) -> None:
            done[tuple(item["key"])] = item
            if log is not None:
                log.write(json.dumps(item, allow_nan=False) + "\n")
                log.flush()
            bar.update(1)

        if run.workers == 1 or not todo:
            with _one_thread():
                for args in todo:
                    record(_slot({**args, "expert": expert}))
        else:
            with worker_pool(run.workers, _init_split_worker, (settings,)) as pool:
                for item in pool.imap_unordered(_slot, todo):
                    record(item)
    finally:
        bar.close()
        if log is not None:
            log.close()
    return [done[s] for s in run.slots]


class _Streams:
    """Per slot, the problem seeds of its attempts (module docstring) and how far they are classified."""

    def __init__(self, run: _SlotRun, definition: str, classes: dict):
        self.run, self.definition, self.classes = run, definition, classes
        #: whether a hybrid failure needs the global expert's outcome (global_only) or decides the slot alone
        self.global_after_failure = definition == "global_only"
        self.rngs = {s: np.random.default_rng([run.seed, SCENE_TYPES.index(s[0]), PROBLEM_TYPES.index(s[1]), s[2]])
                     for s in run.slots}
        self.seeds = {s: [] for s in run.slots}
        self.checked = {s: 0 for s in run.slots}  # attempts classified in order without a match
        self.submitted = {s: 0 for s in run.slots}  # attempts classified or in flight, from the first
        self.inflight: dict = {}  # class-log key → slot
        self.result: dict = {}  # slot → attempt index of its match, or None (no match in max_attempts)
        self.order = sorted(run.slots, key=lambda s: (SCENE_TYPES.index(s[0]), s[2], PROBLEM_TYPES.index(s[1])))

    def key(self, slot, i: int) -> tuple:
        seeds = self.seeds[slot]
        while len(seeds) <= i:
            seeds.append(int(self.rngs[slot].integers(2**62)))
        return slot[0], slot[1], seeds[i]

    def usable(self, key) -> dict | None:
        """The logged classification of ``key`` if it decides this definition (None: classify it)."""
        entry = self.classes.get(key)
        if entry is not None and entry["class"] == "hybrid_failed" and self.global_after_failure:
            return None
        return entry

    def advance(self, slot) -> bool:
        """Move the slot's cursor over classified attempts; True when the slot has just been decided."""
        while slot not in self.result:
            i = self.checked[slot]
            if i == self.run.max_attempts:
                self.result[slot] = None
                return True
            entry = self.usable(self.key(slot, i))
            if entry is None:
                return False
            if entry["class"] in ACCEPTED[self.definition]:
                self.result[slot] = i
                return True
            self.checked[slot] = i + 1
        return False

    @property
    def exhausted(self) -> list:
        return [s for s, i in self.result.items() if i is None]

    def next_batch(self, size: int) -> list:
        """Up to ``size`` unclassified attempts: one per open slot with nothing in flight, in ``order``; then
        (few slots left open) further attempts of the open slots, round robin. None once a slot is exhausted."""
        out = []
        if self.exhausted:
            return out
        open_slots = [s for s in self.order if s not in self.result]
        for depth in range(self.run.max_attempts):
            added, busy = False, Counter(self.inflight.values())
            for slot in open_slots:
                if len(out) == size:
                    return out
                if busy[slot] > depth:
                    continue
                self.submitted[slot] = max(self.submitted[slot], self.checked[slot])
                while self.submitted[slot] < self.run.max_attempts:
                    key = self.key(slot, self.submitted[slot])
                    self.submitted[slot] += 1
                    if self.usable(key) is None and key not in self.inflight:
                        self.inflight[key] = slot
                        prior = self.classes.get(key)  # a "hybrid_failed" entry: only the global expert runs
                        out.append([*key, prior["hybrid"] or "failed", prior["seconds"]] if prior else list(key))
                        added = True
                        break
            if not added or len(out) == size:
                break
        return out


def _build_classified(run: _SlotRun, definition: str, settings: dict, hybrid: dict, expert, hybrid_expert,
                      batch_size: int, work_dir) -> list[dict]:
    """Slots of a classified definition: problems classified in batches (one task each), logged per problem."""
    log_path = _work_log(work_dir, "classes", [settings, hybrid])
    classes = {tuple(e["key"]): {**e, "class": LEGACY_CLASSES.get(e["class"], e["class"])}
               for e in _read_jsonl(log_path)}
    streams = _Streams(run, definition, classes)
    chosen: dict = {}  # class-log key → problem dict, for this run's problems of the wanted class
    for slot in run.slots:
        streams.advance(slot)
    bar = run.bar(len(streams.result))
    log = open(log_path, "a", encoding="utf-8") if log_path is not None else None

    def handle(entries: list) -> None:
        for e in entries:
            key = tuple(e["key"])
            if e["class"] in ACCEPTED[definition]:
                chosen[key] = e["problem"]
            e = {k: v for k, v in e.items() if k != "problem"}
            classes[key] = e
            if log is not None:
                log.write(json.dumps(e, allow_nan=False) + "\n")
            if streams.advance(streams.inflight.pop(key)):
                bar.update(1)
        if log is not None:
            log.flush()

    try:
        if run.workers == 1:
            with _one_thread():
                while batch := streams.next_batch(batch_size):
                    handle(_classify_batch({"items": batch, "expert": expert, "hybrid": hybrid_expert,
                                            "global_after_failure": streams.global_after_failure}))
        else:
            with worker_pool(run.workers, _init_split_worker, (settings, hybrid)) as pool:
                done: queue.Queue = queue.Queue()
                pending = 0
                while True:
                    while pending < run.workers and (batch := streams.next_batch(batch_size)):
                        pool.apply_async(_classify_batch, ({"items": batch, "global_after_failure":
                                                            streams.global_after_failure},), callback=done.put,
                                         error_callback=done.put)
                        pending += 1
                    if not pending:
                        break
                    out = done.get()
                    pending -= 1
                    if isinstance(out, BaseException):
                        raise out
                    handle(out)
    finally:
        bar.close()
        if log is not None:
            log.close()
    if streams.exhausted:
        groups, rates = {s[:2] for s in run.slots}, {}
        for key, e in classes.items():
            if key[:2] in groups and e["class"] != "unsampled":
                n = rates.setdefault("/".join(key[:2]), [0, 0])
                n[0] += e["class"] in ACCEPTED[definition]
                n[1] += 1
        raise RuntimeError(f"split {run.name!r}: slot {streams.exhausted[0]} found no {definition} problem in "
                           f"{run.max_attempts} attempts, build stopped ({len(streams.result)} of {len(run.slots)} "
                           f"slots decided; the {len(classes)} classified problems are kept in the work dir for a "
                           f"rerun with a higher max_attempts); {definition} among the classified problems: "
                           + ", ".join(f"{k} {a}/{b}" for k, (a, b) in sorted(rates.items())))
    items = []
    for slot in run.slots:
        i = streams.result[slot]
        attempts = [classes[streams.key(slot, a)] for a in range(run.max_attempts if i is None else i + 1)]
        problem = None
        if i is not None:
            key = streams.key(slot, i)
            problem = chosen[key] if key in chosen else _replay(classes[key])
        failures, found = {}, {}
        for e in attempts:
            found[e["class"]] = found.get(e["class"], 0) + 1
            for who in ("hybrid", "global"):
                if e[who] is not None:
                    failures[f"{who}: {e[who]}"] = failures.get(f"{who}: {e[who]}", 0) + 1
        items.append({"key": list(slot), "problem": problem, "attempts": len(attempts),
                      "seconds": sum(e["seconds"] for e in attempts), "failures": failures, "classes": found})
    return items


def _replay(entry: dict) -> dict:
    """The problem dict of a logged class entry, re-sampled (and revised) and checked against its sha256."""
    scene, kind, seed = entry["key"]
    problem = sample_problem(scene, kind, seed)
    if entry["q_reached"] is not None:
        problem = revise_goal(problem, entry["q_reached"])
    d = None if problem is None else problem.to_dict()
    if d is None or checksum([d]) != entry["sha256"]:
        raise RuntimeError(f"the class log's problem {entry['key']} does not replay to the logged problem (sha256 "
                           f"{entry['sha256']}): the sampler changed since it was logged; use a fresh work_dir")
    return d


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


# ---------------------------------------------------------------------------------------------- registry
def _root(root) -> Path:
    return SPLITS_DIR if root is None else Path(root)


def _index(root) -> dict:
    path = _root(root) / INDEX_NAME
    if not path.exists():
        return {"format": INDEX_FORMAT, "version": 1, "splits": {}}
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable split registry ({e})") from None
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT or not isinstance(index.get("splits"), dict):
        raise ValueError(f"{path}: not a {INDEX_FORMAT} registry")
    return index


def _check_version(name: str, version, root, digest: str | None = None) -> int:
    """``version`` as an int >= 1 that may replace the registered ``name``: not below its version, and above
    it unless the problems are the same (``digest`` equal to its sha256; None: not known yet)."""
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"version must be an int >= 1, got {version!r}")
    old = _index(root)["splits"].get(name)
    if old is not None and (old["version"] > version or (old["version"] == version and digest is not None
                                                         and digest != old["sha256"])):
        raise ValueError(f"split {name!r} version {old['version']} is registered in {_root(root) / INDEX_NAME} "
                         f"with other problems (sha256 {old['sha256'][:16]}…); a re-cut needs a higher version "
                         f"than {old['version']} (--version)")
    return version


def write_split(name: str, problems: Sequence[PlanningProblem], record: dict, version: int = 1,
                root: str | os.PathLike | None = None) -> Path:
    """Save ``problems`` as ``<root>/<name>.json.gz`` and register them (version, sha256, ``record``) in
    ``<root>/index.json`` (both written via a temporary file and a rename); returns the split file's path.
    Replacing a registered split with other problems needs a higher version (ValueError otherwise)."""
    _check_version(name, version, root)
    root = _root(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / f"{name}.json.gz"
    tmp = root / f".{name}.tmp.json.gz"
    save_problems(tmp, problems)
    digest = checksum(_stored_dicts(tmp))
    try:
        _check_version(name, version, root, digest)
    except ValueError:
        tmp.unlink()
        raise
    os.replace(tmp, path)
    index = _index(root)
    index["splits"][name] = {"file": path.name, "version": version, "sha256": digest, **record}
    index["splits"] = dict(sorted(index["splits"].items()))
    write_json_atomic(root / INDEX_NAME, index)
    return path


def make_split(name: str, counts: Mapping[str, int] | None = None, seed: int | None = None, expert=None, *,
               version: int | None = None, root: str | os.PathLike | None = None, **build_kwargs) -> Path:
    """:func:`build_split` then :func:`write_split`; returns the split file's path. ``version`` default: the
    recipe's (RECIPES), else 1; a version that cannot replace the registered one fails before building."""
    version = RECIPES.get(name, {}).get("version", 1) if version is None else version
    _check_version(name, version, root)
    problems, record = build_split(name, counts, seed, expert, **build_kwargs)
    return write_split(name, problems, record, version=version, root=root)


def available_splits(root: str | os.PathLike | None = None) -> list[str]:
    """Names registered in the registry whose file is present, sorted."""
    root = _root(root)
    return sorted(n for n, e in _index(root)["splits"].items() if (root / e["file"]).is_file())


def defined_splits(root: str | os.PathLike | None = None) -> dict[str, dict]:
    """Every name with a recipe or a registered file → {"built": file present, "version": the registered
    version or None, "definition": the built file's definition (records before definitions existed: "global")
    or else the recipe's, "recipe": {"definition", "version"} of the next build or None}."""
    registered, built = _index(root)["splits"], set(available_splits(root))
    out = {}
    for name in sorted(set(RECIPES) | set(registered)):
        entry, recipe = registered.get(name) if name in built else None, RECIPES.get(name)
        out[name] = {"built": entry is not None, "version": None if entry is None else entry["version"],
                     "definition": _definition(entry) if entry is not None else recipe["definition"],
                     "recipe": None if recipe is None else {k: recipe[k] for k in ("definition", "version")}}
    return out


def _definition(entry: dict) -> str:
    """A registry record's definition: "global" for records written before definitions existed, the new name
    for records written under the old ones (global_solvable / hybrid_solvable / both_solvable: the exclusive
    classes and both, LEGACY_CLASSES)."""
    definition = entry.get("definition", "global")
    return LEGACY_CLASSES.get(definition, definition)


def _build_command(name: str) -> str:
    return f"raft-gym make-split {name} --workers N --work-dir DIR (raft_gym/data/splits/README.md)"


def split_info(name: str, root: str | os.PathLike | None = None) -> dict:
    """The registry record of ``name`` (``definition`` "global" filled in for records written before
    definitions existed); ValueError naming the build command for a recipe that is not built, else listing
    the available names."""
    entry = _index(root)["splits"].get(name)
    if entry is None or name not in available_splits(root):
        where = "" if root is None else f" in {_root(root)}"
        if name in RECIPES:
            recipe = RECIPES[name]
            raise ValueError(f"split {name!r} is defined ({recipe['definition']}: {DEFINITIONS[recipe['definition']]}) "
                             f"but not built yet{where}; build it with {_build_command(name)}")
        unbuilt = [n for n, d in defined_splits(root).items() if not d["built"]]
        raise ValueError(f"unknown split {name!r}; available splits: {available_splits(root)}; defined but not "
                         f"built: {unbuilt}")
    return {**entry, "definition": _definition(entry)}


_VERIFIED: dict = {}


def _verified_load(name: str, root) -> tuple[Path, list[PlanningProblem] | None]:
    """(path, problems or None when verified earlier): the file's checksum is checked once per process and
    file state (size, mtime)."""
    entry = split_info(name, root)
    path = _root(root) / entry["file"]
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, entry["sha256"])
    if key in _VERIFIED:
        return path, None
    problems = load_problems(path)  # validates the file
    digest = checksum(_stored_dicts(path))
    if digest != entry["sha256"]:
        raise ValueError(f"split {name!r} ({path}) fails its checksum: sha256 {digest}, the registry "
                         f"{_root(root) / INDEX_NAME} records {entry['sha256']} (version {entry['version']}); the "
                         f"file was modified or corrupted: restore it or rebuild it with raft-gym make-split {name}")
    if len(problems) != entry["num_problems"]:
        raise ValueError(f"split {name!r} ({path}) holds {len(problems)} problems, the registry says "
                         f"{entry['num_problems']}")
    _VERIFIED[key] = True
    return path, problems


def split_path(name: str, root: str | os.PathLike | None = None) -> Path:
    """Path of the registered split ``name`` after checking its checksum (ValueError on a mismatch)."""
    return _verified_load(name, root)[0]


def load_split(name: str, root: str | os.PathLike | None = None) -> list[PlanningProblem]:
    """The problems of split ``name``, checksum verified; ValueError for an unknown name (listing the
    available ones) or a file that does not match its registered checksum."""
    path, problems = _verified_load(name, root)
    return problems if problems is not None else load_problems(path)


class BundledSplits(Mapping):
    """Read-only view name → file path of the bundled splits (the registry is read on each access)."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = root

    def __getitem__(self, name: str) -> Path:
        if name not in available_splits(self.root):
            if name in RECIPES:
                split_info(name, self.root)  # raises: defined, not built yet, and how to build it
            raise KeyError(name)
        return split_path(name, self.root)

    def __contains__(self, name) -> bool:
        """Built names, and recipe names not built yet (looking one up raises the ValueError that says how to
        build it); iteration lists the built ones only."""
        return isinstance(name, str) and (name in available_splits(self.root) or name in RECIPES)

    def __iter__(self):
        return iter(available_splits(self.root))

    def __len__(self) -> int:
        return len(available_splits(self.root))

    def __repr__(self) -> str:
        return f"BundledSplits({available_splits(self.root)})"
