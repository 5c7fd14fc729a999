"""Rule "global" of a split build (:mod:`raft_gym.data.split_build`): slot j of (family f, type t) keeps the
first problem of its seed stream ``numpy.random.default_rng([seed, f, t, j])`` that the global expert solves;
finished slots are logged one JSON line each.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from raft_gym.data.split_work import SlotRun, init_split_worker, read_jsonl, work_log_path, worker_expert
from raft_gym.data.workers import one_torch_thread, worker_pool
from raft_gym.problems import PROBLEM_TYPES, sample_problem
from raft_gym.scene.scenes import SCENE_TYPES

__all__ = ["build_global"]


def _slot(args) -> dict:
    """Fill one slot of rule "global" (module docstring) → {key, problem (dict or None), attempts, seconds,
    failures}."""
    expert = args.get("expert") or worker_expert("expert")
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



def _read_slot_log(path: Path | None, max_attempts: int) -> dict:
    """Slots of a slot log whose outcome holds for ``max_attempts`` (solved within it, or failed with at least
    as many attempts)."""
    done = {}
    for item in read_jsonl(path):
        solved = item["problem"] is not None
        if (solved and item["attempts"] <= max_attempts) or (not solved and item["max_attempts"] >= max_attempts):
            done[tuple(item["key"])] = item
    return done



def build_global(run: SlotRun, settings: dict, expert, work_dir) -> list[dict]:
    """Slots of rule "global", one task per slot, logged per slot."""
    log_path = work_log_path(work_dir, "slots", [run.seed, settings])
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
            with one_torch_thread():
                for args in todo:
                    record(_slot({**args, "expert": expert}))
        else:
            with worker_pool(run.workers, init_split_worker, (settings,)) as pool:
                for item in pool.imap_unordered(_slot, todo):
                    record(item)
    finally:
        bar.close()
        if log is not None:
            log.close()
    return [done[s] for s in run.slots]
