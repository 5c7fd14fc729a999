"""Frozen benchmark splits: problem sets the global expert solves, versioned, checksummed, loadable by name.

A split holds ``counts[scene type]`` problems per scene family, in SCENE_TYPES order, then problem-type order
(task_oriented, neutral_start, neutral_goal), then slot order. Problem types per family of n problems
(:func:`type_counts`): ⌊n/3⌋ neutral_start, ⌊n/3⌋ neutral_goal and the rest task_oriented — thirds, with
equal numbers of neutral starts and goals as upstream's neutral test files (benchmark spec §4.2).

Slot j of (family f, type t) draws problem seeds from ``numpy.random.default_rng([seed, f, t, j])`` (indices
in SCENE_TYPES / PROBLEM_TYPES), one ``integers(2**62)`` per attempt, and keeps the first problem
``sample_problem(scene, type, seed)`` whose start and goal the global expert joins
(``GlobalExpert.plan(problem, seed=seed)``: an exact plan within its time limit, smoothed, timed and verified in
pybullet); stored problems are exactly the sampled ones. A slot's problem does not depend on the counts, so
with the same seed and expert a smaller split is a subset of a larger one (``mini`` ⊂ ``global_solvable``)
up to plans that run into the time limit, whose outcome depends on the machine's speed.

Storage: ``<root>/<name>.json.gz`` (:func:`raft_gym.problems.save_problems`) and the registry
``<root>/index.json``: per name the file, ``version``, ``sha256`` of the canonical JSON (:func:`checksum`),
counts, seed, expert settings and build statistics. :func:`load_split` recomputes the checksum and refuses a
file that does not match. The bundled root is ``raft_gym/data/splits/``.
"""
from __future__ import annotations

import datetime
import gzip
import hashlib
import inspect
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Sequence

import numpy as np

from raft_gym import __version__
from raft_gym.data.generate import _init_worker, worker_pool, write_json_atomic
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, load_problems, sample_problem, save_problems
from raft_gym.scene.scenes import SCENE_TYPES

__all__ = ["SPLITS_DIR", "INDEX_NAME", "FULL_COUNTS", "MINI_COUNTS", "RECIPES", "DEFAULT_EXPERT", "type_counts",
           "checksum", "build_split", "write_split", "make_split", "available_splits", "split_info", "split_path",
           "load_split", "BundledSplits"]

SPLITS_DIR = Path(__file__).resolve().parent / "splits"
INDEX_NAME = "index.json"
INDEX_FORMAT = "raft_gym.splits"
FULL_COUNTS = {"tabletop": 600, "cubby": 300, "merged_cubby": 300, "dresser": 600}
MINI_COUNTS = {"tabletop": 20, "cubby": 10, "merged_cubby": 10, "dresser": 20}
#: the named splits: counts and description (seed 0, DEFAULT_EXPERT)
RECIPES = {
    "global_solvable": {"counts": FULL_COUNTS, "description":
                        "1,800 problems (upstream's test-set sizes) whose start and goal the global expert joins"},
    "mini": {"counts": MINI_COUNTS, "description":
             "60 problems, a proportional subset of global_solvable (its first slots), for CI and the demo"},
}
#: GlobalExpert settings of the bundled splits (RRT-Connect within 10 s, as upstream's solvability check)
DEFAULT_EXPERT = {"planner": "rrtconnect", "time_limit": 10.0}
MAX_ATTEMPTS = 20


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


def _expert_settings(expert) -> dict:
    """The constructor settings of a GlobalExpert (every ``__init__`` parameter but ``seed`` / ``device`` that it
    keeps as an attribute of the same name), or of the one a dict of settings makes (defaults filled in)."""
    from raft_gym.experts.global_expert import GlobalExpert

    if isinstance(expert, Mapping):
        expert = _make_expert(dict(expert))
    names = [n for n in inspect.signature(GlobalExpert.__init__).parameters if n not in ("self", "seed", "device")]
    return json.loads(json.dumps({n: getattr(expert, n) for n in names if hasattr(expert, n)}))


# ---------------------------------------------------------------------------------------------- building
_EXPERTS: dict = {}


def _init_split_worker(settings: dict) -> None:
    _init_worker(None)
    from raft_gym.experts.global_expert import GlobalExpert

    _EXPERTS["expert"] = GlobalExpert(**settings)


def _slot(args) -> dict:
    """Fill one slot (module docstring) → {key, problem (dict or None), attempts, seconds, failures}."""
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


def _slot_log(work_dir, seed: int, settings: dict) -> Path | None:
    if work_dir is None:
        return None
    tag = hashlib.sha256(json.dumps([seed, settings], sort_keys=True).encode()).hexdigest()[:12]
    os.makedirs(work_dir, exist_ok=True)
    return Path(work_dir) / f"split-slots-{tag}.jsonl"


def _read_slot_log(path: Path | None, max_attempts: int) -> dict:
    """Slots of a slot log whose outcome holds for ``max_attempts`` (solved within it, or failed with at least
    as many attempts); a line cut short by a kill is ignored."""
    done = {}
    if path is not None and path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                item = json.loads(line)
            except json.JSONDecodeError:
                continue
            solved = item["problem"] is not None
            if (solved and item["attempts"] <= max_attempts) or (not solved and item["max_attempts"] >= max_attempts):
                done[tuple(item["key"])] = item
    return done


def build_split(name: str, counts: Mapping[str, int] | None = None, seed: int = 0, expert=None, *,
                workers: int = 1, max_attempts: int = MAX_ATTEMPTS, work_dir: str | os.PathLike | None = None,
                progress: bool = True) -> tuple[list[PlanningProblem], dict]:
    """Build split ``name`` (module docstring) → (problems, registry record without file / version / sha256).

    ``counts`` default: the recipe of ``name`` (RECIPES), else required. ``expert``: a GlobalExpert, a dict of
    its settings, or None (DEFAULT_EXPERT); with ``workers`` > 1 each worker builds its own from the settings.
    ``work_dir``: where finished slots are logged as they complete, so that a killed build resumes (the log is
    keyed by seed and expert settings, so builds of other names or counts with those share it). A slot whose
    ``max_attempts`` attempts all fail raises RuntimeError after all slots are done (logged ones are kept).
    """
    from tqdm import tqdm

    if not isinstance(name, str) or not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"split name must be a non-empty identifier-like string, got {name!r}")
    if counts is None:
        if name not in RECIPES:
            raise ValueError(f"split {name!r} has no recipe ({sorted(RECIPES)}); pass counts")
        counts = RECIPES[name]["counts"]
    counts = _check_counts(counts)
    for label, value, lo in (("seed", seed, 0), ("workers", workers, 1), ("max_attempts", max_attempts, 1)):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < lo:
            raise ValueError(f"{label} must be an int >= {lo}, got {value!r}")
    settings = _expert_settings(DEFAULT_EXPERT if expert is None else expert)
    if expert is None or isinstance(expert, Mapping):
        expert = None if workers > 1 else _make_expert(settings)
    log_path = _slot_log(work_dir, int(seed), settings)
    done = _read_slot_log(log_path, int(max_attempts))
    slots = [(scene, kind, j) for scene, n in counts.items() for kind, m in type_counts(n).items() for j in range(m)]
    todo = [{"scene": s, "kind": k, "j": j, "seed": int(seed), "max_attempts": int(max_attempts)}
            for s, k, j in slots if (s, k, j) not in done]
    t0 = time.perf_counter()
    bar = tqdm(total=len(slots), initial=len(slots) - len(todo), unit="problem", desc=f"split {name}",
               disable=not progress, dynamic_ncols=True)
    log = open(log_path, "a", encoding="utf-8") if log_path is not None else None
    try:
        def record(item: dict) -> None:
            done[tuple(item["key"])] = item
            if log is not None:
                log.write(json.dumps(item, allow_nan=False) + "\n")
                log.flush()
            bar.update(1)

        if workers == 1 or not todo:
            import torch

            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                for args in todo:
                    record(_slot({**args, "expert": expert}))
            finally:
                torch.set_num_threads(threads)
        else:
            with worker_pool(workers, _init_split_worker, (settings,)) as pool:
                for item in pool.imap_unordered(_slot, todo):
                    record(item)
    finally:
        bar.close()
        if log is not None:
            log.close()
    items = [done[s] for s in slots]
    empty = [tuple(i["key"]) for i in items if i["problem"] is None]
    if empty:
        raise RuntimeError(f"split {name!r}: {len(empty)} slot(s) found no solvable problem in {max_attempts} "
                           f"attempts (first: {empty[:3]}); raise max_attempts or check the expert")
    problems = [PlanningProblem.from_dict(i["problem"]) for i in items]
    return problems, _record(name, counts, int(seed), settings, int(max_attempts), items,
                             time.perf_counter() - t0, workers)


def _make_expert(settings: dict):
    from raft_gym.experts.global_expert import GlobalExpert

    return GlobalExpert(**settings)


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
    attempts = sum(i["attempts"] for i in items)
    return {"description": RECIPES.get(name, {}).get("description", ""), "counts": counts,
            "type_counts": {s: type_counts(n) for s, n in counts.items()}, "num_problems": len(items),
            "seed": seed, "expert": settings, "max_attempts": max_attempts,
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


def write_split(name: str, problems: Sequence[PlanningProblem], record: dict, version: int = 1,
                root: str | os.PathLike | None = None) -> Path:
    """Save ``problems`` as ``<root>/<name>.json.gz`` and register them (version, sha256, ``record``) in
    ``<root>/index.json`` (both written via a temporary file and a rename); returns the split file's path."""
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"version must be an int >= 1, got {version!r}")
    root = _root(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / f"{name}.json.gz"
    tmp = root / f".{name}.tmp.json.gz"
    save_problems(tmp, problems)
    digest = checksum(_stored_dicts(tmp))
    os.replace(tmp, path)
    index = _index(root)
    index["splits"][name] = {"file": path.name, "version": version, "sha256": digest, **record}
    index["splits"] = dict(sorted(index["splits"].items()))
    write_json_atomic(root / INDEX_NAME, index)
    return path


def make_split(name: str, counts: Mapping[str, int] | None = None, seed: int = 0, expert=None, *,
               version: int = 1, root: str | os.PathLike | None = None, **build_kwargs) -> Path:
    """:func:`build_split` then :func:`write_split`; returns the split file's path."""
    problems, record = build_split(name, counts, seed, expert, **build_kwargs)
    return write_split(name, problems, record, version=version, root=root)


def available_splits(root: str | os.PathLike | None = None) -> list[str]:
    """Names registered in the registry whose file is present, sorted."""
    root = _root(root)
    return sorted(n for n, e in _index(root)["splits"].items() if (root / e["file"]).is_file())


def split_info(name: str, root: str | os.PathLike | None = None) -> dict:
    """The registry record of ``name``; ValueError listing the available names if there is none."""
    entry = _index(root)["splits"].get(name)
    if entry is None or name not in available_splits(root):
        raise ValueError(f"unknown split {name!r}; available splits: {available_splits(root)}")
    return dict(entry)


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
            raise KeyError(name)
        return split_path(name, self.root)

    def __contains__(self, name) -> bool:
        return isinstance(name, str) and name in available_splits(self.root)

    def __iter__(self):
        return iter(available_splits(self.root))

    def __len__(self) -> int:
        return len(available_splits(self.root))

    def __repr__(self) -> str:
        return f"BundledSplits({available_splits(self.root)})"
