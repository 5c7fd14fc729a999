"""Frozen benchmark splits: problem sets classified by the experts, versioned, checksummed, loadable by name.

This module reads them (the registry, loading with checksums: what an env needs, and cheap to import) and
registers a built one (:func:`write_split`); building one (sampling, the experts, worker processes: what
``raft-gym make-split`` needs) is :mod:`raft_gym.data.split_build`.

A split holds ``counts[scene type]`` problems per scene family, in SCENE_TYPES order, then problem-type order
(task_oriented, neutral_start, neutral_goal), then slot order. Problem types per family of n problems
(:func:`type_counts`): ⌊n/3⌋ neutral_start, ⌊n/3⌋ neutral_goal and the rest task_oriented — thirds, with
equal numbers of neutral starts and goals as upstream's neutral test files (benchmark spec §4.2).
Each split meets a **definition** (DEFINITIONS; how a build applies it: :mod:`raft_gym.data.split_build`).
The paper's three test splits (NeurRAFT §V, MπNets' test sets, spec §4.2) follow upstream's ``gen_data.py``:
``global`` (Global-Solvable, and ``mini``), ``hybrid`` (Hybrid-Solvable), ``both`` (Both-Solvable); the
exclusive classes are kept as definitions ``global_only`` / ``hybrid_only`` (not bundled, README.md).
Each paper split has its own ``seed`` (RECIPES), so the three never share a sampled problem.

Storage: ``<root>/<name>.json.gz`` (:func:`raft_gym.problems.save_problems`) and the registry
``<root>/index.json``: per name the file, ``version``, ``sha256`` of the canonical JSON (:func:`checksum`),
counts, seed, definition, expert settings and build statistics. :func:`load_split` recomputes the checksum and
refuses a file that does not match. The bundled root is ``raft_gym/data/splits/``. Names with a recipe
(RECIPES) that are not built yet are listed by :func:`defined_splits`; loading one raises a ValueError that
names the build command.
"""
from __future__ import annotations

import gzip
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Sequence

from raft_gym.data.classify import LEGACY_CLASSES
from raft_gym.files import atomic_path, write_json_atomic
from raft_gym.problems import PlanningProblem, load_problems, save_problems
from raft_gym.validate import check_int

__all__ = ["SPLITS_DIR", "INDEX_NAME", "FULL_COUNTS", "MINI_COUNTS", "DEFINITIONS", "ACCEPTED", "PAPER_SPLITS",
           "RECIPES", "type_counts", "checksum", "check_version", "write_split", "available_splits",
           "defined_splits", "split_info", "split_path", "load_split", "BundledSplits"]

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
RARE_MAX_ATTEMPTS = 3000  # problems tried per slot, hybrid_only (0 of 571 in some family and type: README.md)


def _recipe(counts, definition, version, seed, description):
    out = {"counts": counts, "definition": definition, "version": version, "seed": seed, "description": description}
    if definition == "hybrid_only":
        out["max_attempts"] = RARE_MAX_ATTEMPTS
    return out


#: the paper splits: definition, seed (one per split, so they share no sampled problem), version of the next build
PAPER_SPLITS = {"global_solvable": ("global", 1, 3), "hybrid_solvable": ("hybrid", 2, 3),
                "both_solvable": ("both", 0, 3)}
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


def check_version(name: str, version, root, digest: str | None = None) -> int:
    """``version`` as an int >= 1 that may replace the registered ``name``: not below its version, and above
    it unless the problems are the same (``digest`` equal to its sha256; None: not known yet)."""
    version = check_int("version", version, 1)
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
    check_version(name, version, root)
    root = _root(root)
    path = root / f"{name}.json.gz"
    with atomic_path(path) as tmp:
        save_problems(tmp, problems)
        digest = checksum(_stored_dicts(tmp))
        check_version(name, version, root, digest)
    index = _index(root)
    index["splits"][name] = {"file": path.name, "version": version, "sha256": digest, **record}
    index["splits"] = dict(sorted(index["splits"].items()))
    write_json_atomic(root / INDEX_NAME, index)
    return path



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


def _verified_load(name: str, root) -> Path:
    """The path of split ``name`` after checking its checksum against the registry (once per process and file
    state: size, mtime). Only the stored dicts are read and hashed: a file that matches its registered sha256 is
    the file that was validated when it was written, so no problem is constructed here."""
    entry = split_info(name, root)
    path = _root(root) / entry["file"]
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, entry["sha256"])
    if key in _VERIFIED:
        return path
    try:
        stored = _stored_dicts(path)
    except (OSError, EOFError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"split {name!r} ({path}) is not a readable problems file ({type(e).__name__}: {e}): "
                         f"restore it or rebuild it with raft-gym make-split {name}") from None
    digest = checksum(stored)
    if digest != entry["sha256"]:
        raise ValueError(f"split {name!r} ({path}) fails its checksum: sha256 {digest}, the registry "
                         f"{_root(root) / INDEX_NAME} records {entry['sha256']} (version {entry['version']}); the "
                         f"file was modified or corrupted: restore it or rebuild it with raft-gym make-split {name}")
    if len(stored) != entry["num_problems"]:
        raise ValueError(f"split {name!r} ({path}) holds {len(stored)} problems, the registry says "
                         f"{entry['num_problems']}")
    _VERIFIED[key] = True
    return path


def split_path(name: str, root: str | os.PathLike | None = None) -> Path:
    """Path of the registered split ``name`` after checking its checksum (ValueError on a mismatch)."""
    return _verified_load(name, root)


def load_split(name: str, root: str | os.PathLike | None = None) -> list[PlanningProblem]:
    """The problems of split ``name``, checksum verified; ValueError for an unknown name (listing the
    available ones) or a file that does not match its registered checksum."""
    return load_problems(_verified_load(name, root))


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
