"""Sharded, multi-process, resumable demonstration generation (``raft-gym generate``).

Work plan. ``num_demos`` demos are cut into ``ceil(num_demos / shard_size)`` shards of ``shard_size`` slots (the
last one smaller). Slot j of shard k draws everything from its own generator (seeds and their disjointness from
the benchmark splits: :mod:`raft_gym.data.shards`): its (scene type, problem type) from the mix, then up to
``max_attempts`` problem seeds. An attempt samples ``sample_problem(scene type, problem type, problem seed)``
and asks the global expert (``GlobalExpert.plan(problem, seed=problem seed)``, which returns only
pybullet-verified trajectories); the first verified plan fills the slot, a slot whose attempts all fail stays
empty (counted in the stats). Shard k's rows are therefore a function of (seed, k, the settings, the generator
version) alone, whatever the number of workers — except that a plan which runs into ``time_limit`` depends on
the machine's speed (with the default ``clock="cpu"`` not on its load: the limit counts the worker's own CPU
time). The global expert plans with generate's ``planner_range`` (1 rad) and a 2 s CPU limit, chosen for the
cost per demo (docs/RESULTS.md, "The global expert's cost"); the split builds keep the expert's own defaults
(wall clock).

Experts (``expert``): "global" as above; "hybrid" fills a slot with the first attempt that the hybrid expert
(:class:`raft_gym.experts.HybridExpert`, an open re-implementation of upstream's task-space plan + geometric
fabrics tracking) solves, its path the row's hybrid path; "both" with the first attempt the global expert
solves (upstream's rule) plus the hybrid expert's path of that problem when it passes. Hybrid attempts of a
shard run in rounds, batched through the controller.

Mix ("mixed", the final set of upstream, benchmark spec §3.3): scene types tabletop 1/3, cubby 1/6, merged
cubby 1/6, dresser 1/3; problem types (``type_mix`` "upstream") task-oriented 1/2, neutral start 1/4, neutral
goal 1/4 (neutral pairs are planned both ways upstream, so start / goal are equally frequent), or ("splits")
thirds, the bundled test splits' mix.

Files in ``out``. Shard k is written once its slots are done, as the compact shard ``shard_{k:05d}.npz``
(:mod:`raft_gym.data.compact`: seeds, the scene by seed, the global expert's simplified path, hybrid paths dense,
bytes per demo in docs/DATA.md; written to a temporary file then renamed, so a killed worker leaves no partial
file), its settings and per-family attempt statistics in its ``meta.json``. Run again with the same settings
(``workers`` / ``backend`` may differ), a run skips every shard that opens and carries the same settings, removes the temporaries killed workers left and
redoes the others: no corrupt, duplicated or missing rows after any number of kills. Directories of older
generator versions (1: HDF5 shards, 2: format 1 compact shards) are not resumed (one line says so); their shard
files stay readable demo files.
``manifest.json`` (written atomically after every shard) makes the directory a versioned demo set
(:mod:`raft_gym.data.demo_set`: checksums, export, regeneration): the settings, the generator version, the
equivalent command, the source commit, the seed derivation, per shard its file, sha256, bytes, demos and
commit, the counts per family / type / expert, bytes per demo and the timings; ``demos_per_s_per_core`` per
family is demos / (sampling + planning seconds) of that family, each worker running on one core.

Workers: ``backend="mp"`` a spawn-context ``multiprocessing.Pool`` (``workers`` = 1 runs in this process)
whose initialiser sets one torch thread; ``backend="ray"`` the same shard function as a ray task
(``num_cpus=1``), needing the ``ray`` extra: unless ray is already initialised, ``ray.init(address=$RAY_ADDRESS)``
when that variable is set (an existing cluster), else ``ray.init(num_cpus=workers)`` (a local one). A ray task
writes its shard on its own node and returns the bytes, which the driver writes under ``out``. Same rows on
every backend (tested).
"""
from __future__ import annotations

import datetime
import json
import math
import multiprocessing as mp
import os
import queue
import tempfile
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import torch

from raft_gym import __version__
from raft_gym.data.demo_set import MANIFEST_NAME, source_commit
from raft_gym.data.shards import (GENERATOR_VERSION, TYPE_MIXES, ShardTask, empty_stats, init_worker, read_shard_summary,
                                  run_shard, shard_path)
from raft_gym.data.workers import worker_pool
from raft_gym.experts.ompl_tools import CLOCKS, PLANNERS
from raft_gym.files import sha256_file, write_atomic, write_json_atomic
from raft_gym.problems import PROBLEM_TYPES
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.validate import check_choice, check_int, check_positive

__all__ = ["BACKENDS", "EXPERTS", "GenerateConfig", "shard_tasks", "generate_command", "generate"]

BACKENDS = ("mp", "ray")
EXPERTS = ("global", "hybrid", "both")
RAY_MISSING = "backend 'ray' needs the optional ray extra, which is not installed: pip install 'raft-gym[ray]'"
SHORT = {"tabletop": "tab", "cubby": "cub", "merged_cubby": "mcub", "dresser": "dre"}
GENERATE_RANGE = 1.0  # rad: RRT-Connect's extension length for generate (OMPL's default is 0.2 x the extent)


@dataclass(frozen=True)
class GenerateConfig:
    """Settings of a generation run (validated; ValueError naming the bad one). ``scene`` / ``problem_type``:
    a type or "mixed"; ``planner`` / ``time_limit`` (s) go to the expert(s); ``expert`` (module docstring,
    "Experts") which expert fills the slots: "global" (default), "hybrid" or "both". The global expert's
    ``planner_range`` (rad; None: OMPL's default) and the ``clock`` of its ``time_limit`` ("cpu": the same work
    per problem however loaded the machine is; "wall": MπNets' semantics, the split builds') are generate's
    own defaults, chosen for cost per demo (docs/RESULTS.md, "The global expert's cost"). ``type_mix`` of a
    "mixed" ``problem_type``: "upstream" (task-oriented 1/2, neutral start / goal 1/4 each) or "splits" (thirds,
    the bundled test splits' mix)."""

    out: str
    num_demos: int
    scene: str = "mixed"
    problem_type: str = "mixed"
    workers: int = 1
    shard_size: int = 100
    planner: str = "rrtconnect"
    time_limit: float = 2.0
    seed: int = 0
    backend: str = "mp"
    max_attempts: int = 10
    progress: bool = True
    expert: str = "global"
    planner_range: float | None = GENERATE_RANGE
    clock: str = "cpu"
    type_mix: str = "upstream"

    def __post_init__(self):
        object.__setattr__(self, "out", os.fspath(self.out))
        for name, lo in (("num_demos", 1), ("workers", 1), ("shard_size", 1), ("seed", 0), ("max_attempts", 1)):
            object.__setattr__(self, name, check_int(name, getattr(self, name), lo))
        for name, value, allowed in (("scene", self.scene, (*SCENE_TYPES, "mixed")),
                                     ("problem_type", self.problem_type, (*PROBLEM_TYPES, "mixed")),
                                     ("planner", self.planner, PLANNERS), ("backend", self.backend, BACKENDS),
                                     ("expert", self.expert, EXPERTS), ("clock", self.clock, CLOCKS),
                                     ("type_mix", self.type_mix, tuple(TYPE_MIXES))):
            check_choice(name, value, allowed)
        object.__setattr__(self, "time_limit", check_positive("time_limit", self.time_limit))
        if self.planner_range is not None:
            object.__setattr__(self, "planner_range", check_positive("planner_range", self.planner_range))

    def fingerprint(self) -> dict:
        """The settings that decide the rows: everything but ``out``, ``workers``, ``backend``, ``progress``,
        plus the generator version."""
        skip = {"out", "workers", "backend", "progress"}
        return {**{f.name: getattr(self, f.name) for f in fields(self) if f.name not in skip},
                "generator": GENERATOR_VERSION}


def shard_tasks(cfg: GenerateConfig, commit: dict | None = None) -> list[ShardTask]:
    n = math.ceil(cfg.num_demos / cfg.shard_size)
    return [ShardTask(k, min(cfg.shard_size, cfg.num_demos - k * cfg.shard_size), shard_path(cfg.out, k),
                      cfg.fingerprint(), commit) for k in range(n)]


def generate_command(settings: dict, out: str) -> str:
    """The ``raft-gym generate`` command line that makes the rows of ``settings`` under ``out`` (any
    ``--workers``)."""
    options = [f"--{k.replace('_', '-')} {settings[k]}" for k in
               ("num_demos", "scene", "problem_type", "shard_size", "planner", "time_limit", "seed", "max_attempts",
                "expert")]
    # settings of runs before these options existed carry neither: they planned with OMPL's range, wall clock
    planner_range = settings.get("planner_range")
    options += [f"--planner-range {'ompl' if planner_range is None else planner_range}",
                f"--clock {settings.get('clock', 'wall')}", f"--type-mix {settings.get('type_mix', 'upstream')}"]
    return f"raft-gym generate --out {out} " + " ".join(options)


def _ray_shard(task: ShardTask) -> tuple[dict, bytes]:
    """A ray task: the shard written in a temporary directory of the worker's node, returned with its bytes (the
    driver writes them under ``out``, so ``out`` need not be on a filesystem the cluster's nodes share)."""
    init_worker(None)
    with tempfile.TemporaryDirectory(prefix="raft_gym_shard_") as tmp:
        local = replace(task, path=os.path.join(tmp, os.path.basename(task.path)))
        summary = run_shard(local)
        with open(local.path, "rb") as f:
            return summary, f.read()


def _ray_init(workers: int) -> None:
    """Connect to the cluster at ``RAY_ADDRESS`` when it is set (its nodes' CPUs decide the parallelism), else
    start a local one of ``workers`` CPUs."""
    import ray

    address = os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address)
    else:
        ray.init(num_cpus=workers, include_dashboard=False)



# ---------------------------------------------------------------------------------------------- the run
class _Progress:
    """tqdm bar over demos with per-family counts and the success rate of attempts."""

    def __init__(self, cfg: GenerateConfig, done: list[dict]):
        from tqdm import tqdm

        self.demos = {f: 0 for f in SCENE_TYPES}
        self.attempts = self.ok = 0
        for summary in done:
            for scene, kinds in summary["stats"].items():
                self.demos[scene] += sum(v["demos"] for v in kinds.values())
        self.bar = tqdm(total=cfg.num_demos, initial=sum(self.demos.values()), unit="demo", dynamic_ncols=True,
                        disable=not cfg.progress, desc="generate", smoothing=0.05)
        self._postfix()

    def _postfix(self) -> None:
        rate = f"{100 * self.ok / self.attempts:.0f}%" if self.attempts else "-"
        self.bar.set_postfix_str(" ".join(f"{SHORT[f]}={n}" for f, n in self.demos.items()) + f" accepted={rate}",
                                 refresh=False)

    def event(self, scene: str, ok: bool) -> None:
        self.attempts += 1
        self.ok += ok
        self.demos[scene] += ok
        self._postfix()
        self.bar.update(int(ok))

    def shard(self, summary: dict, live: bool) -> None:
        """A finished shard; without live events (ray) its counts arrive here at once."""
        if not live:
            for scene, kinds in summary["stats"].items():
                for v in kinds.values():
                    self.attempts += v["attempts"]
                    self.ok += v["demos"]
                    self.demos[scene] += v["demos"]
                    self.bar.update(v["demos"])
        self._postfix()
        self.bar.refresh()

    def finish(self, summaries: list[dict]) -> None:
        """Final counts from the shard summaries (live events may still be in flight), then close."""
        self.demos = {f: 0 for f in SCENE_TYPES}
        for summary in summaries:
            for scene, kinds in summary["stats"].items():
                self.demos[scene] += sum(v["demos"] for v in kinds.values())
        self.bar.n = sum(self.demos.values())
        self._postfix()
        self.bar.refresh()
        self.bar.close()


def _totals(summaries: list[dict]) -> dict:
    by_family: dict = {}
    for summary in summaries:
        for scene, kinds in summary["stats"].items():
            for kind, v in kinds.items():
                acc = by_family.setdefault(scene, {}).setdefault(kind, empty_stats())
                for key in ("attempts", "demos", "global_paths", "hybrid_paths", "sample_s", "plan_s"):
                    acc[key] += v[key]
                for reason, n in v["failures"].items():
                    acc["failures"][reason] = acc["failures"].get(reason, 0) + n
    per_core, solved = {}, {}
    for scene, kinds in by_family.items():
        demos = sum(v["demos"] for v in kinds.values())
        busy = sum(v["sample_s"] + v["plan_s"] for v in kinds.values())
        attempts = sum(v["attempts"] for v in kinds.values())
        per_core[scene] = demos / busy if busy > 0 else None
        solved[scene] = demos / attempts if attempts else None
    attempts = sum(v["attempts"] for k in by_family.values() for v in k.values())
    demos = sum(s["demos"] for s in summaries)
    paths = {e: sum(v[f"{e}_paths"] for k in by_family.values() for v in k.values()) for e in ("global", "hybrid")}
    return {"demos": demos, "paths": paths, "attempts": attempts, "solved_fraction": demos / attempts if attempts else None,
            "empty_slots": sum(len(s["empty_slots"]) for s in summaries), "solved_fraction_by_family": solved,
            "demos_per_s_per_core": per_core, "by_family": by_family}


def _manifest(cfg, tasks, summaries: dict, files: dict, history: dict, status: str) -> dict:
    """The run's manifest (module docstring); ``files``: shard index → (sha256, bytes) of the finished ones;
    ``history``: its ``runs`` and the format ``upgrades`` of earlier shards (raft_gym.data.demo_set)."""
    shards = []
    for t in tasks:
        entry = {"index": t.index, "file": os.path.basename(t.path), "slots": t.num_slots,
                 "status": "done" if t.index in summaries else "pending"}
        if t.index in summaries:
            summary = summaries[t.index]
            entry.update(demos=summary["demos"], sha256=files[t.index][0], bytes=files[t.index][1],
                         commit=summary.get("commit"), wall_s=summary["wall_s"])
        shards.append(entry)
    counts = _totals([summaries[k] for k in sorted(summaries)])
    size = sum(b for _, b in files.values())
    settings = cfg.fingerprint()
    return {"format": "raft_gym.generate_manifest", "version": 2, "generator": GENERATOR_VERSION,
            "creator": f"raft_gym {__version__}", "status": status, "command": generate_command(settings, cfg.out),
            "commit": history["runs"][-1]["commit"], "args": asdict(cfg), "settings": settings,
            "seeds": {"seed": cfg.seed, "derivation": "slot j of shard k draws from numpy default_rng([TRAINING_DOMAIN "
                      "= 0x7261667467656E31, seed, k, j]): scene type, problem type, then one problem seed "
                      "2**62 + integers(2**62) per attempt (raft_gym/data/shards.py)"},
            "shards": shards, "counts": counts, "bytes": size,
            "bytes_per_demo": size / counts["demos"] if counts["demos"] else None, **history}


def _load_history(path: str, settings: dict) -> dict:
    """``runs`` (and ``upgrades``, where the shards were upgraded) of the manifest at ``path``, if it is one."""
    if not os.path.exists(path):
        return {"runs": []}
    try:
        with open(path, encoding="utf-8") as f:
            old = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {"runs": []}
    if not isinstance(old, dict):  # not a manifest (or a corrupt one): rewritten by this run
        return {"runs": []}
    stored = old.get("settings")
    if isinstance(stored, dict) and stored.get("generator", 1) != settings["generator"]:
        raise ValueError(f"{path} belongs to a run of generator version {stored.get('generator', 1)}, this raft-gym "
                         f"writes version {settings['generator']} (raft_gym/data/shards.py); use another --out "
                         f"directory (the old shard files stay readable as demo files)")
    if stored != settings:
        raise ValueError(f"{path} belongs to a run with settings {stored}, this run has {settings}; "
                         f"use another --out directory")
    return {"runs": list(old.get("runs", [])), **({"upgrades": old["upgrades"]} if "upgrades" in old else {})}


def _run_tasks(cfg: GenerateConfig, todo: list[ShardTask], progress: _Progress, on_done) -> None:
    """Run ``todo`` on the configured backend, calling ``on_done(summary)`` as shards finish."""
    if cfg.backend == "ray":
        import ray

        if not ray.is_initialized():
            _ray_init(cfg.workers)
        remote = ray.remote(num_cpus=1)(_ray_shard)
        paths = {task.index: task.path for task in todo}
        pending = [remote.remote(t) for t in todo]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            summary, data = ray.get(ready[0])
            write_atomic(paths[summary["index"]], data)
            progress.shard(summary, live=False)
            on_done(summary)
        return
    if cfg.workers == 1:
        events, threads = queue.SimpleQueue(), torch.get_num_threads()
        init_worker(events)
        try:
            for task in todo:
                summary = run_shard(task)
                while not events.empty():
                    scene, _, ok = events.get()
                    progress.event(scene, ok)
                progress.shard(summary, live=True)
                on_done(summary)
        finally:
            init_worker(None)
            torch.set_num_threads(threads)
        return
    events = mp.get_context("spawn").Queue()
    with worker_pool(cfg.workers, init_worker, (events,)) as pool:
        pending = [pool.apply_async(run_shard, (t,)) for t in todo]
        while pending:
            try:
                scene, _, ok = events.get(timeout=0.2)
                progress.event(scene, ok)
            except queue.Empty:
                pass
            for r in [r for r in pending if r.ready()]:
                pending.remove(r)
                summary = r.get()  # re-raises a worker's exception
                progress.shard(summary, live=True)
                on_done(summary)


def _remove_stale_temporaries(paths: list[str]) -> None:
    """Delete the temporaries that killed writers of ``paths`` (the manifest, unfinished shards) left beside
    them (named by :func:`raft_gym.files.atomic_path`: ``.<stem>.<random>.tmp<suffix>``)."""
    for path in map(Path, paths):
        for stale in path.parent.glob(f".{path.stem}.*.tmp{path.suffix}"):
            stale.unlink(missing_ok=True)


def generate(cfg: GenerateConfig) -> dict:
    """Run (or resume) the generation job of ``cfg``; returns the final manifest (also in ``out``)."""
    if not isinstance(cfg, GenerateConfig):
        raise ValueError(f"generate needs a GenerateConfig, got {type(cfg).__name__}")
    if cfg.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ImportError(RAY_MISSING) from None
    os.makedirs(cfg.out, exist_ok=True)
    manifest_path = os.path.join(cfg.out, MANIFEST_NAME)
    history = _load_history(manifest_path, cfg.fingerprint())
    runs = history["runs"]
    commit = source_commit()
    tasks = shard_tasks(cfg, commit)
    summaries, files = {}, {}

    def finished(index: int, path: str, summary: dict) -> None:
        summaries[index], files[index] = summary, (sha256_file(path), os.path.getsize(path))

    for t in tasks:
        found = read_shard_summary(t.path, t.settings)
        if found is not None:
            finished(t.index, t.path, found)
    todo = [t for t in tasks if t.index not in summaries]
    _remove_stale_temporaries([manifest_path, *(t.path for t in todo)])
    run = {"started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "commit": commit, "workers": cfg.workers, "backend": cfg.backend, "shards_skipped": len(summaries),
           "shards_done": 0, "demos": 0, "wall_s": 0.0}
    runs.append(run)
    t0 = time.perf_counter()

    def on_done(summary: dict) -> None:
        finished(summary["index"], tasks[summary["index"]].path, summary)
        run["shards_done"] += 1
        run["demos"] += summary["demos"]
        run["wall_s"] = time.perf_counter() - t0
        run["demos_per_s"] = run["demos"] / run["wall_s"] if run["wall_s"] > 0 else None
        write_json_atomic(manifest_path, _manifest(cfg, tasks, summaries, files, history, "running"))

    write_json_atomic(manifest_path, _manifest(cfg, tasks, summaries, files, history, "running"))
    progress = _Progress(cfg, list(summaries.values()))
    try:
        _run_tasks(cfg, todo, progress, on_done)
    finally:
        progress.finish(list(summaries.values()))
    run["wall_s"] = time.perf_counter() - t0
    manifest = _manifest(cfg, tasks, summaries, files, history, "complete")
    write_json_atomic(manifest_path, manifest)
    return manifest
