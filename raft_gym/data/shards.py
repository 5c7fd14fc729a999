"""The shards of a ``raft-gym generate`` run (:mod:`raft_gym.data.generate` has the work plan, the seeds and
the file layout): a shard's task, its slots filled by the global and / or the hybrid expert in a worker
process, and the summary of a finished shard file.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from raft_gym.data.hdf5 import SEQUENCE_LENGTH, DatasetReader
from raft_gym.data.hdf5_write import DemoRecord, write_shard
from raft_gym.problems import sample_problem

__all__ = ["SCENE_MIX", "PROBLEM_MIX", "SHARD_ATTR", "ShardTask", "shard_path", "init_worker", "run_shard",
           "read_shard_summary", "same_settings", "empty_stats"]

SCENE_MIX = {"tabletop": 1 / 3, "cubby": 1 / 6, "merged_cubby": 1 / 6, "dresser": 1 / 3}
PROBLEM_MIX = {"task_oriented": 1 / 2, "neutral_start": 1 / 4, "neutral_goal": 1 / 4}
SHARD_ATTR = "raft_gym_shard"


def same_settings(stored, settings: dict) -> bool:
    """Stored shard / manifest settings equal ``settings``, a missing ``expert`` key counting as "global"."""
    if not isinstance(stored, dict):
        return False
    norm = lambda s: {k: v for k, v in s.items() if not (k == "expert" and v == "global")}  # noqa: E731
    return norm(stored) == norm(settings)



@dataclass(frozen=True)
class ShardTask:
    """One shard's work: slots ``[0, num_slots)`` of shard ``index`` (picklable; sent to workers)."""

    index: int
    num_slots: int
    path: str
    settings: dict  # GenerateConfig.fingerprint()


def shard_path(out: str | os.PathLike, index: int) -> str:
    return os.path.join(os.fspath(out), f"shard_{index:05d}.h5")



def _draw(rng: np.random.Generator, choice: str, mix: dict) -> str:
    names = list(mix)
    return names[int(rng.choice(len(names), p=list(mix.values())))] if choice == "mixed" else choice



_WORKER: dict = {"events": None, "experts": {}}


def init_worker(events=None) -> None:
    """Worker initialiser: one torch thread, the optional progress queue."""
    torch.set_num_threads(1)
    _WORKER["events"] = events


def _expert(planner: str, time_limit: float, kind: str = "global"):
    """This process's GlobalExpert (``kind`` "global") or HybridExpert ("hybrid") for (planner, time_limit),
    created on first use."""
    key = (os.getpid(), planner, time_limit, kind)
    if key not in _WORKER["experts"]:
        from raft_gym.experts.global_expert import GlobalExpert
        from raft_gym.experts.hybrid_expert import HybridExpert

        _WORKER["experts"] = {k: v for k, v in _WORKER["experts"].items() if k[0] == os.getpid()}
        _WORKER["experts"][key] = (GlobalExpert if kind == "global" else HybridExpert)(planner=planner,
                                                                                        time_limit=time_limit)
    return _WORKER["experts"][key]


def empty_stats() -> dict:
    return {"attempts": 0, "demos": 0, "sample_s": 0.0, "plan_s": 0.0, "failures": {}}


def run_shard(task: ShardTask) -> dict:
    """Fill the slots of ``task`` (module docstring), write the shard atomically and return its summary
    (the ``raft_gym_shard`` attribute: index, settings, slots, demos, empty slots, per-family stats, wall_s)."""
    s = task.settings
    if s.get("expert", "global") != "global":
        return _run_hybrid_shard(task)
    expert = _expert(s["planner"], s["time_limit"])
    t0 = time.perf_counter()
    stats: dict = {}
    records, empty = [], []
    for j in range(task.num_slots):
        rng = np.random.default_rng([s["seed"], task.index, j])
        scene, kind = _draw(rng, s["scene"], SCENE_MIX), _draw(rng, s["problem_type"], PROBLEM_MIX)
        st = stats.setdefault(scene, {}).setdefault(kind, empty_stats())
        for _ in range(s["max_attempts"]):
            seed = int(rng.integers(2**62))
            st["attempts"] += 1
            t = time.perf_counter()
            try:
                problem = sample_problem(scene, kind, seed)
            except RuntimeError:
                problem, reason = None, "sampling: no valid problem in the scenes tried"
            st["sample_s"] += time.perf_counter() - t
            result = None
            if problem is not None:
                t = time.perf_counter()
                result = expert.plan(problem, seed=seed)
                st["plan_s"] += time.perf_counter() - t
                reason = None if result is not None else (expert.last_result.reason or "expert failed")
            if _WORKER["events"] is not None:
                _WORKER["events"].put((scene, kind, result is not None))
            if result is not None:
                st["demos"] += 1
                records.append(DemoRecord.from_problem(problem, result.trajectory, expert="global",
                                                       planning_time=float(result.planning_time)))
                break
            st["failures"][reason] = st["failures"].get(reason, 0) + 1
        else:
            empty.append(j)
    summary = {"index": task.index, "settings": s, "slots": task.num_slots, "demos": len(records),
               "empty_slots": empty, "stats": stats, "wall_s": time.perf_counter() - t0}
    write_shard(task.path, records, attrs={SHARD_ATTR: json.dumps(summary)})
    return summary


def _run_hybrid_shard(task: ShardTask) -> dict:
    """:func:`run_shard` for ``expert`` "hybrid" / "both", in rounds: round r gives every slot still empty its
    r-th attempt (the same problem seeds as the global run), plans the attempts' task-space paths, and tracks
    them in one batched controller run. "hybrid": the first attempt the hybrid expert solves fills the slot
    (global_solutions zeros). "both": the first attempt the global expert solves fills it, as upstream (a pair
    whose global plan fails is dropped) and the hybrid expert's demo of it is stored when it passes
    (hybrid_solutions zeros otherwise). Rows keep the sampled problem; the hybrid demo's target is FK of its
    last configuration (hindsight goal revision, spec §4.2)."""
    s = task.settings
    mode = s["expert"]
    hybrid = _expert(s["planner"], s["time_limit"], "hybrid")
    glob = _expert(s["planner"], s["time_limit"]) if mode == "both" else None
    t0 = time.perf_counter()
    stats: dict = {}
    rngs, families = [], []
    for j in range(task.num_slots):
        rng = np.random.default_rng([s["seed"], task.index, j])
        families.append((_draw(rng, s["scene"], SCENE_MIX), _draw(rng, s["problem_type"], PROBLEM_MIX)))
        rngs.append(rng)
    filled: dict = {}
    for _ in range(s["max_attempts"]):
        open_slots = [j for j in range(task.num_slots) if j not in filled]
        if not open_slots:
            break
        batch = []  # (slot, problem, seed, global result or None)
        for j in open_slots:
            scene, kind = families[j]
            st = stats.setdefault(scene, {}).setdefault(kind, {**empty_stats(), "hybrid_demos": 0})
            seed = int(rngs[j].integers(2**62))
            st["attempts"] += 1
            t = time.perf_counter()
            try:
                problem = sample_problem(scene, kind, seed)
            except RuntimeError:
                problem = None
            st["sample_s"] += time.perf_counter() - t
            if problem is None:
                reason = "sampling: no valid problem in the scenes tried"
                st["failures"][reason] = st["failures"].get(reason, 0) + 1
                continue
            g = None
            if glob is not None:
                t = time.perf_counter()
                g = glob.plan(problem, seed=seed)
                st["plan_s"] += time.perf_counter() - t
                if g is None:
                    reason = glob.last_result.reason or "expert failed"
                    st["failures"][reason] = st["failures"].get(reason, 0) + 1
                    if _WORKER["events"] is not None:
                        _WORKER["events"].put((scene, kind, False))
                    continue
            batch.append((j, problem, seed, g))
        if not batch:
            continue
        t = time.perf_counter()
        results = hybrid.solve_batch([b[1] for b in batch], [b[2] for b in batch])
        share = (time.perf_counter() - t) / len(batch)
        for (j, problem, seed, g), h in zip(batch, results):
            scene, kind = families[j]
            st = stats[scene][kind]
            st["plan_s"] += share
            ok = h.success or g is not None
            if not h.success:
                reason = f"hybrid: {h.reason or 'failed'}"
                st["failures"][reason] = st["failures"].get(reason, 0) + 1
            if _WORKER["events"] is not None:
                _WORKER["events"].put((scene, kind, ok))
            if not ok:
                continue
            st["demos"] += 1
            st["hybrid_demos"] += int(h.success)
            global_traj = g.trajectory if g is not None else np.zeros((SEQUENCE_LENGTH, 7))
            filled[j] = DemoRecord.from_problem(
                problem, global_traj, h.trajectory if h.success else None, expert=mode,
                planning_time=float((g.planning_time if g is not None else 0.0) + h.planning_time))
    empty = [j for j in range(task.num_slots) if j not in filled]
    records = [filled[j] for j in sorted(filled)]
    summary = {"index": task.index, "settings": s, "slots": task.num_slots, "demos": len(records),
               "empty_slots": empty, "stats": stats, "wall_s": time.perf_counter() - t0}
    write_shard(task.path, records, attrs={SHARD_ATTR: json.dumps(summary)})
    return summary



def read_shard_summary(path: str, settings: dict) -> dict | None:
    """The summary of the finished shard at ``path``, None if there is none yet; ValueError if the file is not
    a shard of a run with these settings (shards are renamed into place complete, so a killed run leaves none
    half written)."""
    if not os.path.exists(path):
        return None
    try:
        summary = json.loads(DatasetReader(path).attrs[SHARD_ATTR])
        reader = DatasetReader(path, expert="hybrid" if summary.get("settings", {}).get("expert") == "hybrid"
                               else "global")
        demos = summary["demos"]
    except (ValueError, KeyError, TypeError, AttributeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not a finished raft-gym generate shard ({type(e).__name__}: {e}); remove it "
                         f"or use another --out directory") from None
    if not same_settings(summary.get("settings"), settings):
        raise ValueError(f"{path} was written with settings {summary.get('settings')}, this run has {settings}; "
                         f"use another --out directory")
    if len(reader) != demos:
        raise ValueError(f"{path} holds {len(reader)} demos, its summary says {demos}")
    return summary

