"""The shards of a ``raft-gym generate`` run (:mod:`raft_gym.data.generate` has the work plan and the file
layout): the seeds of a slot, a shard's task, its slots filled by the global and / or the hybrid expert in a
worker process, written as a compact shard (:mod:`raft_gym.data.compact`), and the summary of a finished one.

Seeds (generator version GENERATOR_VERSION). Slot j of shard k of a run seeded ``seed`` draws from
``numpy.random.default_rng([TRAINING_DOMAIN, seed, k, j])`` (:func:`slot_rng`): its (scene type, problem type)
from the mix, then one problem seed per attempt, ``TRAINING_SEED_OFFSET + integers(2**62)`` ∈ [2**62, 2**63).
The benchmark splits (:mod:`raft_gym.data.split_global`, :mod:`raft_gym.data.split_classified`) draw their
problem seeds as ``integers(2**62)`` ∈ [0, 2**62) from streams that start with the split's seed, so no training
problem seed is a split's problem seed: training and test problems are disjoint by construction (the scenes and
starts / goals they sample are checked by :func:`raft_gym.data.leakage.check_disjoint`). ``TRAINING_DOMAIN``
(≥ 2**32, two seed words) keeps the training streams apart from the split streams as well.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from raft_gym.data.compact import CompactShard
from raft_gym.data.compact_write import DemoRow, write_compact_shard
from raft_gym.problems import sample_problem

__all__ = ["GENERATOR_VERSION", "TRAINING_DOMAIN", "TRAINING_SEED_OFFSET", "SCENE_MIX", "PROBLEM_MIX", "TYPE_MIXES", "ShardTask",
           "shard_path", "slot_rng", "draw_problem_seed", "init_worker", "run_shard", "read_shard_summary",
           "empty_stats"]

#: 1: HDF5 shards, slot streams default_rng([seed, k, j]), problem seeds integers(2**62); 2: compact shards and
#: the training seed domain (module docstring); 3: the same rows in format 2 (scenes from seeds, global paths as
#: the expert's simplified path)
GENERATOR_VERSION = 3
TRAINING_DOMAIN = 0x72616674_67656E31  # "raftgen1"
TRAINING_SEED_OFFSET = 2**62
SCENE_MIX = {"tabletop": 1 / 3, "cubby": 1 / 6, "merged_cubby": 1 / 6, "dresser": 1 / 3}
PROBLEM_MIX = {"task_oriented": 1 / 2, "neutral_start": 1 / 4, "neutral_goal": 1 / 4}
#: problem-type mixes of a "mixed" run (``type_mix``): upstream's (it plans neutral pairs both ways, so half are
#: task-oriented) and the bundled test splits' thirds
TYPE_MIXES = {"upstream": PROBLEM_MIX, "splits": {t: 1 / 3 for t in PROBLEM_MIX}}


@dataclass(frozen=True)
class ShardTask:
    """One shard's work: slots ``[0, num_slots)`` of shard ``index`` (picklable; sent to workers)."""

    index: int
    num_slots: int
    path: str
    settings: dict  # GenerateConfig.fingerprint()
    commit: dict | None = None  # the source commit that writes it (demo_set.source_commit), kept in its summary


def shard_path(out: str | os.PathLike, index: int) -> str:
    return os.path.join(os.fspath(out), f"shard_{index:05d}.npz")


def slot_rng(seed: int, shard: int, slot: int) -> np.random.Generator:
    """The generator of slot ``slot`` of shard ``shard`` of a run seeded ``seed`` (module docstring)."""
    return np.random.default_rng([TRAINING_DOMAIN, seed, shard, slot])


def draw_problem_seed(rng: np.random.Generator) -> int:
    """The next attempt's problem seed, in the training range [2**62, 2**63)."""
    return TRAINING_SEED_OFFSET + int(rng.integers(2**62))


def _draw(rng: np.random.Generator, choice: str, mix: dict) -> str:
    names = list(mix)
    return names[int(rng.choice(len(names), p=list(mix.values())))] if choice == "mixed" else choice


_WORKER: dict = {"events": None, "experts": {}}


def init_worker(events=None) -> None:
    """Worker initialiser: one torch thread, the optional progress queue."""
    torch.set_num_threads(1)
    _WORKER["events"] = events


def _expert(settings: dict, kind: str = "global"):
    """This process's GlobalExpert (``kind`` "global") or HybridExpert ("hybrid") for a run's settings (planner,
    time_limit; the global expert's planner_range and clock, absent from runs made before they existed: OMPL's
    range, wall clock), created on first use."""
    options = {"planner": settings["planner"], "time_limit": settings["time_limit"]}
    if kind == "global":
        options.update(planner_range=settings.get("planner_range"), clock=settings.get("clock", "wall"))
    key = (os.getpid(), kind, *sorted(options.items()))
    if key not in _WORKER["experts"]:
        from raft_gym.experts.global_expert import GlobalExpert
        from raft_gym.experts.hybrid_expert import HybridExpert

        _WORKER["experts"] = {k: v for k, v in _WORKER["experts"].items() if k[0] == os.getpid()}
        _WORKER["experts"][key] = (GlobalExpert if kind == "global" else HybridExpert)(**options)
    return _WORKER["experts"][key]


def empty_stats() -> dict:
    return {"attempts": 0, "demos": 0, "global_paths": 0, "hybrid_paths": 0, "sample_s": 0.0, "plan_s": 0.0,
            "failures": {}}


def _count(st: dict, key: str, reason: str) -> None:
    st[key][reason] = st[key].get(reason, 0) + 1


def _event(scene: str, kind: str, ok: bool) -> None:
    if _WORKER["events"] is not None:
        _WORKER["events"].put((scene, kind, ok))


def _sample(scene: str, kind: str, seed: int, st: dict):
    """The attempt's problem, None (counted) when the sampler finds none."""
    t = time.perf_counter()
    try:
        return sample_problem(scene, kind, seed)
    except RuntimeError:
        _count(st, "failures", "sampling: no valid problem in the scenes tried")
        return None
    finally:
        st["sample_s"] += time.perf_counter() - t
        st["attempts"] += 1


def _finish(task: ShardTask, rows: dict, stats: dict, t0: float) -> dict:
    """Write the shard of ``rows`` (slot → DemoRow) and return its summary."""
    ordered = [rows[j] for j in sorted(rows)]
    for r in ordered:
        st = stats[r.problem.scene_type][r.problem.problem_type]
        st["demos"] += 1
        st["global_paths"] += r.global_path is not None
        st["hybrid_paths"] += r.hybrid_path is not None
    summary = {"index": task.index, "settings": task.settings, "slots": task.num_slots, "demos": len(ordered),
               "empty_slots": [j for j in range(task.num_slots) if j not in rows], "stats": stats,
               "commit": task.commit, "wall_s": time.perf_counter() - t0}
    write_compact_shard(task.path, ordered, summary)
    return summary


def _slots(task: ShardTask) -> list[tuple[str, str, np.random.Generator]]:
    s = task.settings
    out = []
    for j in range(task.num_slots):
        rng = slot_rng(s["seed"], task.index, j)
        mix = TYPE_MIXES[s.get("type_mix", "upstream")]   # runs made before type_mix existed: upstream's
        out.append((_draw(rng, s["scene"], SCENE_MIX), _draw(rng, s["problem_type"], mix), rng))
    return out


def run_shard(task: ShardTask) -> dict:
    """Fill the slots of ``task`` (module docstring), write the shard atomically and return its summary
    (also in the shard's meta.json: index, settings, slots, demos, empty slots, per-family stats, wall_s)."""
    s = task.settings
    if s["expert"] != "global":
        return _run_hybrid_shard(task)
    expert = _expert(s)
    t0 = time.perf_counter()
    stats: dict = {}
    rows = {}
    for j, (scene, kind, rng) in enumerate(_slots(task)):
        st = stats.setdefault(scene, {}).setdefault(kind, empty_stats())
        for attempt in range(s["max_attempts"]):
            seed = draw_problem_seed(rng)
            problem = _sample(scene, kind, seed, st)
            result = None
            if problem is not None:
                t = time.perf_counter()
                result = expert.plan(problem, seed=seed)
                st["plan_s"] += time.perf_counter() - t
                if result is None:
                    _count(st, "failures", expert.last_result.reason or "expert failed")
            _event(scene, kind, result is not None)
            if result is not None:
                rows[j] = DemoRow(j, attempt, problem, result.trajectory, None, float(result.planning_time),
                                  result.path, result.max_deviation)
                break
    return _finish(task, rows, stats, t0)


def _run_hybrid_shard(task: ShardTask) -> dict:
    """:func:`run_shard` for ``expert`` "hybrid" / "both", in rounds: round r gives every slot still empty its
    r-th attempt (the same problem seeds as the global run), plans the attempts' task-space paths, and tracks
    them in one batched controller run. "hybrid": the first attempt the hybrid expert solves fills the slot
    (no global path). "both": the first attempt the global expert solves fills it, as upstream (a pair whose
    global plan fails is dropped) and the hybrid expert's demo of it is stored when it passes. Rows keep the
    sampled problem; the hybrid demo's target is FK of its last configuration (hindsight goal revision, spec
    §4.2)."""
    s = task.settings
    hybrid = _expert(s, "hybrid")
    glob = _expert(s) if s["expert"] == "both" else None
    t0 = time.perf_counter()
    stats: dict = {}
    slots = _slots(task)
    rows: dict = {}
    for attempt in range(s["max_attempts"]):
        batch = []  # (slot, problem, seed, global result or None)
        for j, (scene, kind, rng) in enumerate(slots):
            if j in rows:
                continue
            st = stats.setdefault(scene, {}).setdefault(kind, empty_stats())
            seed = draw_problem_seed(rng)
            problem = _sample(scene, kind, seed, st)
            if problem is None:
                continue
            g = None
            if glob is not None:
                t = time.perf_counter()
                g = glob.plan(problem, seed=seed)
                st["plan_s"] += time.perf_counter() - t
                if g is None:
                    _count(st, "failures", glob.last_result.reason or "expert failed")
                    _event(scene, kind, False)
                    continue
            batch.append((j, problem, seed, g))
        if not batch:
            continue
        t = time.perf_counter()
        results = hybrid.solve_batch([b[1] for b in batch], [b[2] for b in batch])
        share = (time.perf_counter() - t) / len(batch)
        for (j, problem, seed, g), h in zip(batch, results):
            scene, kind, _ = slots[j]
            st = stats[scene][kind]
            st["plan_s"] += share
            if not h.success:
                _count(st, "failures", f"hybrid: {h.reason or 'failed'}")
            ok = h.success or g is not None
            _event(scene, kind, ok)
            if ok:
                rows[j] = DemoRow(j, attempt, problem, None if g is None else g.trajectory,
                                  h.trajectory if h.success else None,
                                  float((g.planning_time if g is not None else 0.0) + h.planning_time),
                                  None if g is None else g.path, None if g is None else g.max_deviation)
    return _finish(task, rows, stats, t0)


def read_shard_summary(path: str, settings: dict) -> dict | None:
    """The summary of the finished shard at ``path``, None if there is none yet; ValueError if the file is not
    a shard of a run with these settings (shards are renamed into place complete, so a killed run leaves none
    half written)."""
    if not os.path.exists(path):
        return None
    try:
        shard = CompactShard(path)
    except ValueError as e:
        raise ValueError(f"{path} is not a finished raft-gym generate shard ({e}); remove it or use another --out "
                         f"directory") from None
    summary = shard.summary
    if not isinstance(summary, dict) or summary.get("settings") != settings:
        raise ValueError(f"{path} was written with settings {summary.get('settings')}, this run has {settings}; "
                         f"use another --out directory")
    if len(shard) != summary.get("demos"):
        raise ValueError(f"{path} holds {len(shard)} demos, its summary says {summary.get('demos')}")
    return summary
