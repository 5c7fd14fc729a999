"""A ``raft-gym generate`` directory as a versioned demo set (e.g. ``data/demos/v1/``): its manifest, the
checksums the loaders verify, the export to MπNets' HDF5 layout, the regeneration of a shard from its
manifest entry, and the upgrade of its shards to the current format.

``manifest.json`` (written by :mod:`raft_gym.data.generate`): ``settings`` (the row-deciding settings and the
``generator`` version), ``command`` (the equivalent ``raft-gym generate`` line), ``commit`` ({sha, dirty} of
the raft_gym sources that ran, per run and per shard), ``seeds`` (the derivation), ``shards`` (per shard
``file``, ``status``, ``demos``, ``sha256`` of the file, ``bytes``), ``counts`` (demos, paths per expert, per
family and problem type: attempts, demos, global_paths, hybrid_paths, failures), ``bytes_per_demo``, and
``upgrades`` (each format upgrade: when, commit, shards rewritten).
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np

from raft_gym.data.compact import FORMAT_VERSION, CompactShard
from raft_gym.data.compact_write import upgrade_shard
from raft_gym.data.hdf5 import SEQUENCE_LENGTH
from raft_gym.data.hdf5_write import DatasetWriter, DemoRecord
from raft_gym.files import sha256_file, write_json_atomic

__all__ = ["MANIFEST_NAME", "source_commit", "read_manifest", "verified_shards", "merge_run",
           "regenerate_shard", "upgrade_demo_set"]

MANIFEST_NAME = "manifest.json"


def source_commit() -> dict:
    """{"sha": HEAD of the git checkout holding raft_gym, "dirty": whether raft_gym/ has uncommitted changes};
    None values outside a git checkout."""
    package = Path(__file__).resolve().parents[1]

    def git(*args) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=package, capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    sha = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no", "--", ".") if sha else None
    return {"sha": sha, "dirty": None if status is None else bool(status)}


def read_manifest(run_dir: str | os.PathLike) -> dict:
    """The manifest of a generate directory; ValueError naming it when absent or not a manifest."""
    path = Path(run_dir) / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{run_dir}: no readable {MANIFEST_NAME} ({e}); is it a raft-gym generate directory?"
                         ) from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("shards"), list) or \
            not isinstance(manifest.get("settings"), dict):
        raise ValueError(f"{path}: not a raft-gym generate manifest (no shards / settings)")
    return manifest


def verified_shards(run_dir: str | os.PathLike, complete: bool = False) -> list[Path]:
    """The finished shards of a generate directory in shard order, each checked against its manifest sha256
    (ValueError, one line naming the shard, on a mismatch or a missing file); ``complete``: also refuse a run
    with unfinished shards. Manifests of generator version 1 (no checksums) list their files unchecked."""
    run_dir = Path(run_dir)
    manifest = read_manifest(run_dir)
    pending = [s["file"] for s in manifest["shards"] if s.get("status") != "done"]
    if complete and pending:
        raise ValueError(f"{run_dir}: {len(pending)} shard(s) not finished ({', '.join(pending[:5])}"
                         f"{', …' if len(pending) > 5 else ''}); run the same raft-gym generate command again first")
    out = []
    for entry in manifest["shards"]:
        if entry.get("status") != "done":
            continue
        path = run_dir / entry["file"]
        if not path.is_file():
            raise ValueError(f"{path}: listed as done in {run_dir / MANIFEST_NAME} but missing")
        digest = sha256_file(path) if "sha256" in entry else None
        if digest is not None and digest != entry["sha256"]:
            raise ValueError(f"{path}: sha256 {digest[:16]}… does not match {entry['sha256'][:16]}… "
                             f"in {run_dir / MANIFEST_NAME}: the shard was modified or corrupted; restore it or "
                             f"regenerate it (raft_gym.data.demo_set.regenerate_shard)")
        out.append(path)
    return out


def _records(shard: CompactShard, expert: str) -> list[DemoRecord]:
    c = shard.columns
    rows = {e: dict(zip(shard.paths(e)[0].tolist(), shard.paths(e)[1])) for e in ("global", "hybrid")}
    zeros = np.zeros((SEQUENCE_LENGTH, 7), np.float32)
    return [DemoRecord.from_problem(shard.problem(i), rows["global"].get(i, zeros), rows["hybrid"].get(i),
                                    expert=expert, planning_time=float(c["planning_time"][i]))
            for i in range(len(shard))]


def merge_run(run_dir: str | os.PathLike, out_path: str | os.PathLike) -> str:
    """Export a finished generate directory (checksums verified) as one HDF5 file in MπNets' layout plus
    raft_gym's extras (:mod:`raft_gym.data.hdf5`; rows in shard order, zeros where an expert has no path,
    ``problem_json`` of each row's stored problem), atomically; returns ``out_path``."""
    paths = verified_shards(run_dir, complete=True)
    manifest = read_manifest(run_dir)
    shards = [CompactShard(p) for p in paths]
    widths = [0, 0]
    for shard in shards:
        cols = shard.scene_columns(min_width=1)
        widths = [max(widths[0], cols["cuboid_mask"].shape[1]), max(widths[1], cols["cylinder_mask"].shape[1])]
    attrs = {"generate_settings": json.dumps(manifest["settings"]),
             "merged_from": json.dumps([[p.name, len(s)] for p, s in zip(paths, shards)])}
    with DatasetWriter(out_path, max_cuboids=widths[0], max_cylinders=widths[1], attrs=attrs) as writer:
        for shard in shards:
            writer.append(_records(shard, manifest["settings"]["expert"]))
    return writer.path


def regenerate_shard(run_dir: str | os.PathLike, index: int, out_dir: str | os.PathLike) -> Path:
    """Rebuild shard ``index`` of a generate directory from its manifest entry into ``out_dir`` (same file
    name), in this process; its rows equal the original's (timings aside) unless a plan ran into the time
    limit. ValueError if the manifest was written by another generator version."""
    from raft_gym.data.shards import GENERATOR_VERSION, ShardTask, init_worker, run_shard, shard_path  # experts
    from raft_gym.data.workers import one_torch_thread

    manifest = read_manifest(run_dir)
    settings = manifest["settings"]
    if settings.get("generator", 1) != GENERATOR_VERSION:
        raise ValueError(f"{run_dir}: generator version {settings.get('generator', 1)}, this raft-gym regenerates "
                         f"version {GENERATOR_VERSION} only")
    entry = next((s for s in manifest["shards"] if s["index"] == index), None)
    if entry is None:
        raise ValueError(f"{run_dir}: no shard {index} in {MANIFEST_NAME}")
    path = Path(shard_path(out_dir, index))
    with one_torch_thread():
        init_worker(None)
        run_shard(ShardTask(index, entry["slots"], str(path), settings, source_commit()))
    return path


def upgrade_demo_set(run_dir: str | os.PathLike) -> int:
    """Rewrite the finished format 2 shards of a generate directory (checksums verified first) as format 3
    (:func:`raft_gym.data.compact_write.upgrade_shard`: same rows), updating each one's sha256 / bytes in the
    manifest as it goes and recording the upgrade there; returns how many were rewritten. Rerun, it skips the
    shards already upgraded; a kill between a shard's rename and the manifest's write leaves that shard's
    sha256 unmatched, which the rerun's check names (restore the shard from git and rerun)."""
    import datetime

    run_dir = Path(run_dir)
    manifest_path = run_dir / MANIFEST_NAME
    verified_shards(run_dir)
    manifest = read_manifest(run_dir)
    record = {"utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "commit": source_commit(), "to_format": FORMAT_VERSION, "shards": 0}
    for entry in manifest["shards"]:
        if entry.get("status") != "done" or not upgrade_shard(run_dir / entry["file"]):
            continue
        entry.update(sha256=sha256_file(run_dir / entry["file"]), bytes=(run_dir / entry["file"]).stat().st_size)
        manifest["bytes"] = sum(e.get("bytes", 0) for e in manifest["shards"] if e.get("status") == "done")
        demos = manifest.get("counts", {}).get("demos")
        manifest["bytes_per_demo"] = manifest["bytes"] / demos if demos else None
        if not record["shards"]:
            manifest.setdefault("upgrades", []).append(record)
        record["shards"] += 1
        write_json_atomic(manifest_path, manifest)
    return record["shards"]
