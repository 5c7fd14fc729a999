"""The classified definitions of a split build (:mod:`raft_gym.data.split_build`): per slot, the problems of its
seed stream are sampled and classified (:func:`raft_gym.data.classify.classify_problems`) in batches until one
has an outcome the definition accepts (ACCEPTED); every classified problem is logged one JSON line each, keyed
by (family, type, problem seed), so builds sharing a work dir classify each problem once.
"""
from __future__ import annotations

import json
import queue
import time
from collections import Counter

import numpy as np

from raft_gym.data.classify import LEGACY_CLASSES, classify_problems, revise_goal
from raft_gym.data.split_work import SlotRun, init_split_worker, read_jsonl, work_log_path, worker_expert
from raft_gym.data.splits import ACCEPTED, checksum
from raft_gym.data.workers import one_torch_thread, worker_pool
from raft_gym.problems import PROBLEM_TYPES, sample_problem
from raft_gym.scene.scenes import SCENE_TYPES

__all__ = ["build_classified"]


def _classify_batch(args) -> list[dict]:
    """Sample and classify the problems ``args["items"]`` ([scene, kind, problem seed] each, + [hybrid failure
    reason, its CPU seconds] where a "hybrid_failed" entry is completed; the global expert after a hybrid
    failure iff ``args["global_after_failure"]``) → class-log entries {key, class, q_reached, hybrid, global,
    seconds, sha256} plus ``problem`` (the dict a split stores)."""
    glob = args.get("expert") or worker_expert("expert")
    hyb = args.get("hybrid") or worker_expert("hybrid")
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



class _Streams:
    """Per slot, the problem seeds of its attempts (module docstring) and how far they are classified."""

    def __init__(self, run: SlotRun, definition: str, classes: dict):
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


def build_classified(run: SlotRun, definition: str, settings: dict, hybrid: dict, expert, hybrid_expert,
                      batch_size: int, work_dir) -> list[dict]:
    """Slots of a classified definition: problems classified in batches (one task each), logged per problem."""
    log_path = work_log_path(work_dir, "classes", [settings, hybrid])
    classes = {tuple(e["key"]): {**e, "class": LEGACY_CLASSES.get(e["class"], e["class"])}
               for e in read_jsonl(log_path)}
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
            with one_torch_thread():
                while batch := streams.next_batch(batch_size):
                    handle(_classify_batch({"items": batch, "expert": expert, "hybrid": hybrid_expert,
                                            "global_after_failure": streams.global_after_failure}))
        else:
            with worker_pool(run.workers, init_split_worker, (settings, hybrid)) as pool:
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

